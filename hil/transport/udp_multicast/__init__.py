"""hil_udp_multicast: python-can's udp_multicast wire with a kernel receive filter and a lean per-frame path."""
