"""vccs-hil: controller daemon, codec and control laws for a valve-controlled asymmetric cylinder."""
