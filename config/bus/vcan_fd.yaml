# SocketCAN on vcan0 with CAN FD frames (python-can's socketcan `fd: true`; the interface needs MTU 72:
# ip link set vcan0 mtu 72, as scripts/with-vcan sets it). A real FD controller also needs its bit rates:
# ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on (the kernel's side; python-can only opens it).
interface: socketcan
channel: vcan0
fd: true
