# python-can's own udp_multicast interface on the same group: the same datagrams as the
# udp_multicast profile (hil_udp_multicast), so either side may use either; for comparison
# (python-can's per-frame path, no kernel filter) and for stock tools such as
# python -m can.viewer -i udp_multicast -c 239.74.163.2. Network rule as for udp_multicast:
# a private network namespace with loopback alone, hop_limit 0.
interface: udp_multicast
channel: 239.74.163.2
hop_limit: 0
