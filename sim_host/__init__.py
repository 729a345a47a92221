"""The simulated world and the simulator process (see sim_host/README.md)."""
