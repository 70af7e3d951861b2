"""CRC-16/CCITT-FALSE, the frame check of the serial protocol.

Parameters as in the CRC RevEng catalogue, where this CRC is also listed as
CRC-16/IBM-3740. Its Hamming distance is 4 for messages up to 32,751 bits,
so every 1-, 2- and 3-bit error in a frame is detected, as is every burst of
up to 16 bits; other random corruption passes with probability 2**-16.
"""

from __future__ import annotations

import binascii

CRC_NAME = "CRC-16/CCITT-FALSE"
CRC_WIDTH = 16  # [bits]
CRC_POLY = 0x1021  # x^16 + x^12 + x^5 + 1, normal (MSB-first) form
CRC_INIT = 0xFFFF
CRC_REFIN = False
CRC_REFOUT = False
CRC_XOROUT = 0x0000
CRC_CHECK = 0x29B1  # CRC of the nine ASCII bytes "123456789"
#: CRC over a message followed by its own CRC sent high byte first.
CRC_RESIDUE = 0x0000


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data``.

    ``binascii.crc_hqx`` computes exactly this polynomial MSB-first with no
    final XOR, table-driven in C; starting it at 0xFFFF gives CCITT-FALSE.
    """
    return binascii.crc_hqx(data, CRC_INIT)
