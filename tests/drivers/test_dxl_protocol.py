"""Byte vectors for Protocol 2.0 framing. Expected bytes are the e-Manual's worked examples."""

import pytest

from colloc.base.errors import PacketError
from colloc.drivers import dxl_protocol as p
from colloc.drivers.dxl_protocol import ErrorCode, Instruction


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# ROBOTIS e-Manual, Protocol 2.0, "Instruction Details" examples
PING_1 = h("FF FF FD 00 01 03 00 01 19 4E")
PING_BCAST = h("FF FF FD 00 FE 03 00 01 31 42")
PING_1_STATUS = h("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
READ_1_POS = h("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
READ_1_STATUS = h("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")
WRITE_1_GOAL_512 = h("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")
EMPTY_STATUS_1 = h("FF FF FD 00 01 04 00 55 00 A1 0C")
REBOOT_1 = h("FF FF FD 00 01 03 00 08 2F 4E")
SYNC_READ_1_2 = h("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA")
SYNC_READ_STATUS_2 = h("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE")
SYNC_WRITE_1_2 = h("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87")


def test_crc_check_value():
    assert p.crc16(b"123456789") == 0xFEE8
    assert p.crc16(b"") == 0


def test_crc_of_manual_packets():
    for packet in (PING_1, READ_1_POS, WRITE_1_GOAL_512, SYNC_WRITE_1_2, READ_1_STATUS):
        assert p.crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")


def test_builders_match_manual_examples():
    assert p.ping_packet(1) == PING_1
    assert p.ping_packet(p.BROADCAST_ID) == PING_BCAST
    assert p.read_packet(1, 132, 4) == READ_1_POS
    assert p.write_packet(1, 116, (512).to_bytes(4, "little")) == WRITE_1_GOAL_512
    assert p.reboot_packet(1) == REBOOT_1
    assert p.sync_read_packet(132, 4, [1, 2]) == SYNC_READ_1_2
    goals = {1: (150).to_bytes(4, "little"), 2: (170).to_bytes(4, "little")}
    assert p.sync_write_packet(116, 4, goals) == SYNC_WRITE_1_2
    assert p.status_packet(1, 0, h("06 04 26")) == PING_1_STATUS
    assert p.status_packet(1) == EMPTY_STATUS_1


def test_parse_status_packets():
    st = p.parse_status(PING_1_STATUS)
    assert (st.dxl_id, st.error, st.hardware_alert, st.params) == (1, ErrorCode.NONE, False,
                                                                    h("06 04 26"))
    st = p.parse_status(SYNC_READ_STATUS_2)
    assert st.dxl_id == 2 and int.from_bytes(st.params, "little") == 2079
    assert st.ok


def test_parse_instruction_packet():
    pk = p.parse_packet(SYNC_READ_1_2)
    assert pk.dxl_id == p.BROADCAST_ID and pk.instruction == Instruction.SYNC_READ
    assert pk.params == h("84 00 04 00 01 02")


def test_error_byte_is_an_enum_with_the_alert_bit_apart():
    st = p.parse_status(p.status_packet(3, 0x80 | ErrorCode.DATA_LIMIT, b""))
    assert st.error is ErrorCode.DATA_LIMIT and isinstance(st.error, ErrorCode)
    assert st.hardware_alert and not st.ok
    alert_only = p.parse_status(p.status_packet(3, 0x80))
    assert alert_only.error is ErrorCode.NONE and alert_only.hardware_alert
    odd = p.parse_status(p.status_packet(3, 0x2A))
    assert isinstance(odd.error, ErrorCode) and int(odd.error) == 0x2A
    assert odd.error.name == "UNKNOWN_0x2a"


def test_stuffing_round_trip_and_examples():
    assert p.stuff(h("FF FF FD")) == h("FF FF FD FD")
    assert p.stuff(h("01 FF FF FD 02 FF FF FD")) == h("01 FF FF FD FD 02 FF FF FD FD")
    assert p.stuff(h("FF FF FD FD")) == h("FF FF FD FD FD")
    assert p.stuff(h("FF FD FF FF")) == h("FF FD FF FF")
    for raw in (b"", h("FF"), h("FF FF FD"), h("FF FF FF FD"), h("FF FF FD FD FD"),
                h("FD FF FF FD FF FF FD 00"), bytes(range(256)) * 2):
        assert p.unstuff(p.stuff(raw), strict=True) == raw


def test_unstuff_lenient_accepts_unstuffed_sdk_payloads():
    assert p.unstuff(h("FF FF FD 00")) == h("FF FF FD 00")
    with pytest.raises(PacketError):
        p.unstuff(h("FF FF FD 00"), strict=True)


def test_stuffed_payload_on_the_wire():
    data = h("FF FF FD 00")  # a Goal Position whose bytes look like a header
    packet = p.write_packet(1, 116, data)
    assert packet[5] == 3 + 6 + 1  # LEN counts the stuffing byte
    assert packet[7:-2] == h("03 74 00 FF FF FD FD 00")
    assert p.crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")
    parsed = p.parse_packet(packet)
    assert parsed.params == h("74 00") + data
    st = p.parse_status(p.status_packet(1, 0, h("FF FF FD")))
    assert st.params == h("FF FF FD")


def test_header_inside_a_stuffed_payload_is_not_a_packet_start():
    parser = p.PacketParser()
    packet = p.write_packet(1, 116, h("FF FF FD 00"))
    parser.feed(packet[:-3])  # everything up to the stuffing, not the end
    assert parser.next_packet() is None
    parser.feed(packet[-3:])
    assert parser.next_packet().params == h("74 00 FF FF FD 00")


def test_leading_garbage_is_skipped_and_counted():
    garbage = h("00 FF 13 FF FF FD 37 FF FF")
    st = p.parse_status(garbage + READ_1_STATUS)
    assert int.from_bytes(st.params, "little") == 166
    parser = p.PacketParser()
    parser.feed(garbage + READ_1_STATUS + h("FF FF"))
    assert parser.next_packet().instruction == Instruction.STATUS
    assert parser.discarded_bytes == len(garbage)
    assert parser.next_packet() is None and parser.buffered == 2  # a possible header start


def test_bad_crc_raises_then_resynchronises():
    bad = READ_1_STATUS[:-1] + bytes([READ_1_STATUS[-1] ^ 0xFF])
    with pytest.raises(PacketError, match="CRC"):
        p.parse_status(bad)
    parser = p.PacketParser()
    parser.feed(bad + PING_1_STATUS)
    with pytest.raises(PacketError):
        parser.next_packet()
    assert parser.crc_errors == 1
    assert p.as_status(parser.next_packet()).params == h("06 04 26")


def test_bad_frame_hiding_a_good_packet_is_recovered():
    # a false header whose LEN swallows the real packet: the CRC fails, the real one survives
    parser = p.PacketParser()
    parser.feed(h("FF FF FD 00 01 0C 00") + READ_1_STATUS)
    assert [pk.params for pk in parser.packets()] == [h("00 A6 00 00 00")]
    assert parser.crc_errors == 1


def test_truncation():
    for cut in range(len(READ_1_STATUS)):
        with pytest.raises(PacketError):
            p.parse_status(READ_1_STATUS[:cut])
    parser = p.PacketParser()
    for byte in READ_1_STATUS:  # one byte at a time, as a slow serial port delivers them
        assert parser.next_packet() is None
        parser.feed(bytes([byte]))
    assert parser.next_packet().dxl_id == 1


def test_impossible_ids_and_lengths_are_garbage():
    parser = p.PacketParser()
    parser.feed(h("FF FF FD 00 FF 03 00 01 00 00"))  # id 0xFF
    parser.feed(h("FF FF FD 00 01 01 00 01 00 00"))  # LEN 1 < 3
    parser.feed(h("FF FF FD 00 01 FF 7F"))  # LEN far over the maximum
    parser.feed(PING_1)
    assert parser.packets()[0].instruction == Instruction.PING
    with pytest.raises(PacketError):
        p.parse_status(PING_1)  # an instruction is not a status


def test_needed_bytes_hint():
    parser = p.PacketParser()
    assert parser.needed() == 10
    parser.feed(READ_1_STATUS[:7])
    assert parser.needed() == len(READ_1_STATUS) - 7


@pytest.mark.parametrize("bad", [
    lambda: p.read_packet(p.BROADCAST_ID, 132, 4),
    lambda: p.ping_packet(253),
    lambda: p.ping_packet(-1),
    lambda: p.write_packet(1, 116, b""),
    lambda: p.read_packet(1, 70000, 1),
    lambda: p.sync_read_packet(132, 4, []),
    lambda: p.sync_read_packet(132, 4, [1, 1]),
    lambda: p.sync_write_packet(116, 4, {1: b"\x00"}),
    lambda: p.status_packet(1, 256),
])
def test_builders_reject_bad_arguments(bad):
    with pytest.raises(PacketError):
        bad()
