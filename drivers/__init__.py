"""Real device drivers implementing station.interfaces."""
