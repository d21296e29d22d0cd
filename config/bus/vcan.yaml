# SocketCAN on the virtual CAN interface vcan0 (Linux: modprobe vcan; see scripts/with-vcan).
interface: socketcan
channel: vcan0
