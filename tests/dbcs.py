"""Pieces of the small DBC files the codec tests write: the preamble and the E2E signals of byte 0 and 1."""
from __future__ import annotations

#: What every DBC of the tests starts with: two nodes, A sends, B receives.
PREAMBLE = 'VERSION ""\nNS_ :\nBS_:\nBU_: A B\n'

#: CRC in byte 0 and a 4-bit alive counter in the low nibble of byte 1, Intel (hil/codec/e2e.py's layout).
E2E_INTEL = ' SG_ Crc : 0|8@1+ (1,0) [0|255] "-" B\n SG_ Counter : 8|4@1+ (1,0) [0|15] "-" B\n'

#: Motorola (start bit = MSB): CRC in byte 0, the counter in the high nibble of byte 1, as in dbc/rig_example.dbc,
#: so that a signal from bit 11 on runs on into byte 2.
E2E_MOTOROLA = ' SG_ Crc : 7|8@0+ (1,0) [0|255] "-" B\n SG_ Counter : 15|4@0+ (1,0) [0|15] "-" B\n'
