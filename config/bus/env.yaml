# Nothing set: python-can's own conventions choose the interface and channel
# (CAN_INTERFACE / CAN_CHANNEL environment variables, ~/.canrc, can.ini).
{}
