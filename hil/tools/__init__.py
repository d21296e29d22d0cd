"""Tools around the daemon that may run the plant emulator: offline simulation, benchmarks, the monitor, plots, doctor."""
