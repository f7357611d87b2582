"""Fuzz the Protocol 2.0 parser: on any bytes, only PacketError may escape."""

import random

from colloc.base.errors import PacketError
from colloc.drivers import dxl_protocol as p
from colloc.drivers.dxl_protocol import ErrorCode

CASES = 100_000


def _corpus() -> list[bytes]:
    return [
        p.ping_packet(1), p.read_packet(1, 132, 4), p.write_packet(2, 116, b"\xff\xff\xfd\x00"),
        p.sync_read_packet(132, 4, [1, 2, 3]), p.reboot_packet(7),
        p.sync_write_packet(116, 4, {1: b"\x00\x08\x00\x00", 2: b"\xff\xff\xfd\x00"}),
        p.status_packet(1, 0, b"\x24\x04\x2e"), p.status_packet(2, 0x87, b""),
        p.status_packet(3, 0, b"\xff\xff\xfd\xfd\xff\xff\xfd"), p.status_packet(252, 0x80, b"\x01"),
    ]


def _mutate(rng: random.Random, data: bytes, corpus: list[bytes]) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        pos = rng.randrange(len(buf) + 1)
        if op == 0 and buf:  # flip bits
            buf[pos % len(buf)] ^= 1 << rng.randrange(8)
        elif op == 1:  # insert random bytes
            buf[pos:pos] = rng.randbytes(rng.randint(1, 4))
        elif op == 2 and buf:  # delete a run
            del buf[pos:pos + rng.randint(1, 4)]
        elif op == 3:  # truncate
            del buf[pos:]
        elif op == 4:  # splice another packet in
            buf[pos:pos] = rng.choice(corpus)
        elif op == 5:  # inject a header, or a stuffing sequence
            buf[pos:pos] = rng.choice([p.HEADER, b"\xff\xff\xfd", b"\xff\xff\xfd\xfd"])
        elif op == 6 and len(buf) >= 7:  # lie about the length
            buf[5:7] = rng.randrange(0x10000).to_bytes(2, "little")
    return bytes(buf)


def _check_packet(pk: p.Packet) -> None:
    assert 0 <= pk.dxl_id <= p.MAX_ID or pk.dxl_id == p.BROADCAST_ID
    assert isinstance(pk.params, bytes)


def test_only_packet_error_escapes():
    rng = random.Random(20240613)
    corpus = _corpus()
    decoded = 0
    for case in range(CASES):
        kind = case % 3
        if kind == 0:
            data = rng.randbytes(rng.randint(0, 48))
        elif kind == 1:
            data = _mutate(rng, rng.choice(corpus), corpus)
        else:
            data = rng.randbytes(rng.randint(0, 8)) + rng.choice(corpus) + rng.randbytes(
                rng.randint(0, 8))
        try:
            st = p.parse_status(data)
            assert isinstance(st.error, ErrorCode)
            decoded += 1
        except PacketError:
            pass
        if case % 10 == 0:  # the incremental path, in random chunk sizes
            parser = p.PacketParser(max_length=rng.choice([16, 64, 1024]))
            i = 0
            while i < len(data):
                n = rng.randint(1, 8)
                parser.feed(data[i:i + n])
                i += n
                try:
                    pk = parser.next_packet()
                    if pk is not None:
                        _check_packet(pk)
                        p.as_status(pk)
                except PacketError:
                    pass
            for pk in parser.packets():
                _check_packet(pk)
    # the corpus-framed third of the cases with status packets must mostly decode
    assert decoded > CASES // 20
