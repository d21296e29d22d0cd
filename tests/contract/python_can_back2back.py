"""python-can's own back-to-back suite (its test/back2back_test.py) against hil_udp_multicast.

Not collected by our suite: scripts/python-can-contract copies this file into the
``test/`` package of the installed python-can's source distribution and runs it
there, in a private network namespace (the buses send IP multicast). Three pairs:
ours with ours, ours sending to python-can's udp_multicast, and the other way.
Every test is python-can's; only the interfaces and the group are ours.

The suite's thread-safe cases (``TestThreadSafeBus``: 1000 frames at once from 100
threads) are not run: python-can runs them on its virtual interface only. On IP
multicast such a burst overflows a socket's receive buffer and the receivers wait
out their timeouts one after the other, python-can's own udp_multicast alike (it
ran for minutes with both buses stock).
"""
import unittest

from can import CanInterfaceNotImplementedError

from . import back2back_test as b2b

OURS, STOCK = "hil_udp_multicast", "udp_multicast"
GROUP = "239.74.163.2"  # IPv4, host-local in the namespace: nothing leaves the machine


class _OnOurGroup(b2b.Back2BackTestCase):
    CHANNEL_1 = CHANNEL_2 = GROUP

    def test_unique_message_instances(self):
        # udp_multicast has no receive_own_messages; python-can's own udp_multicast class expects this refusal
        with self.assertRaises(CanInterfaceNotImplementedError):
            super().test_unique_message_instances()


class TestOursWithOurs(_OnOurGroup):
    INTERFACE_1 = INTERFACE_2 = OURS


class TestOursToStock(_OnOurGroup):
    INTERFACE_1, INTERFACE_2 = OURS, STOCK


class TestStockToOurs(_OnOurGroup):
    INTERFACE_1, INTERFACE_2 = STOCK, OURS


del _OnOurGroup  # pytest collects every TestCase in the namespace: this one would run python-can's virtual pair

if __name__ == "__main__":
    unittest.main()
