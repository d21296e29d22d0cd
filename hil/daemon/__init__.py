"""The controller daemon: lifecycle, velocity estimate, the control core and its bus loop."""
