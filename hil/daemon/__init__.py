"""The controller daemon: lifecycle, the control core, its bus loop and the operator socket."""
