"""Wire-level UR e-Series controller simulator for the unmodified ur_rtde 1.6.5 client.

RTDE (30004), dashboard (29999), script port (30003) and an emulator of the uploaded control script, on one
loopback address per instance; fault injection in process or over a JSON-lines control port.
See docs/ur-simulator.md.
"""

from simulators.ur_controller.controller import SimConfig, URControllerSim, free_loopback_host
from simulators.ur_controller.faults import FAULT_KINDS, FaultError

__all__ = ["FAULT_KINDS", "FaultError", "SimConfig", "URControllerSim", "free_loopback_host"]
