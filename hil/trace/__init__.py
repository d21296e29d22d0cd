"""CAN traces: record every frame of a run, replay recorded traces through the daemon core, report them."""
