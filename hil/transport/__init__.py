"""The transport: opening the CAN bus from a profile, the private network namespace, and our IP multicast interface."""
