# SocketCAN on a real CAN interface (a rig): bring can0 up at 1 Mbit/s first, see README "Deploy to a rig".
interface: socketcan
channel: can0
