# IP multicast datagrams as a "bus", for hosts without SocketCAN and for the tests: hil's
# hil_udp_multicast interface (hil/transport/udp_multicast/bus.py), python-can's udp_multicast wire format with
# a kernel ID filter and a lean per-frame path; it interoperates with python-can's own
# udp_multicast (profile udp_multicast_stock). Network rule: use it only inside a private
# network namespace with loopback alone (hil demo and scripts/test make one); hop_limit 0
# keeps datagrams on this host even so.
interface: hil_udp_multicast
channel: 239.74.163.2
hop_limit: 0
