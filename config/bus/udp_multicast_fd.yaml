# config/bus/udp_multicast.yaml carrying CAN FD frames (python-can's udp_multicast `fd: true`): for a DBC with
# CAN FD messages (dbc/vccs_fd.dbc). The same network rule: a private network namespace, hop_limit 0.
interface: hil_udp_multicast
channel: 239.74.163.2
hop_limit: 0
fd: true
