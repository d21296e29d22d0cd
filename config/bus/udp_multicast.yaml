# python-can's udp_multicast interface: a "bus" of IP multicast datagrams, for hosts
# without SocketCAN and for the tests. Network rule: use it only inside a private
# network namespace with loopback alone (hil demo and scripts/test make one);
# hop_limit 0 keeps datagrams on this host even so.
interface: udp_multicast
channel: 239.74.163.2
hop_limit: 0
