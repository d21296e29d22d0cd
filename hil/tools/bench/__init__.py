"""hil bench: the timing figures of the project on this machine, each beside its target."""
