"""Wire-level stand-ins for the cell's devices, each runnable as a process."""
