"""The XL430 emulator on its own: motion model on a fake clock, instruction semantics, CLI."""

import os
import random
import select
import signal
import subprocess
import sys
import time
import tty

import pytest

from colloc.drivers import dxl_protocol as p
from colloc.drivers.dxl_control_table import HardwareError
from colloc.drivers.dxl_protocol import ErrorCode
from colloc.drivers.emulate import EmulatedXL430, XL430Emulator


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def u32(v: int) -> bytes:
    return int(v).to_bytes(4, "little", signed=True)


@pytest.fixture
def servo():
    clock = Clock()
    return EmulatedXL430(1, clock=clock, initial_position=1000), clock


def test_moves_at_profile_velocity(servo):
    s, clock = servo
    assert s.write(64, b"\x01") == ErrorCode.NONE
    assert s.write(112, u32(200)) == ErrorCode.NONE  # 200 x 0.229 rev/min
    assert s.write(116, u32(3000)) == ErrorCode.NONE
    counts_per_s = 200 * 0.229 / 60 * 4096
    clock.t += 0.5
    assert s.position_counts == pytest.approx(1000 + 0.5 * counts_per_s)
    assert s.read(122, 1) == (ErrorCode.NONE, b"\x01")
    _, velocity = s.read(128, 4)
    assert int.from_bytes(velocity, "little", signed=True) == 200
    clock.t += 5.0
    assert s.position_counts == 3000
    assert s.read(122, 1)[1] == b"\x00"
    assert int.from_bytes(s.read(132, 4)[1], "little") == 3000


def test_profile_zero_uses_velocity_limit_and_torque_off_holds(servo):
    s, clock = servo
    s.write(116, u32(2000))
    clock.t += 1.0
    assert s.position_counts == 1000  # torque off: no motion
    s.write(64, b"\x01")  # torque on holds where it is: goal becomes present
    assert int.from_bytes(s.read(116, 4)[1], "little") == 1000
    s.write(116, u32(2000))
    clock.t += 0.1
    assert s.position_counts == pytest.approx(1000 + 0.1 * 265 * 0.229 / 60 * 4096)


def test_write_rules(servo):
    s, _ = servo
    assert s.write(132, u32(5)) == ErrorCode.ACCESS  # read-only
    assert s.write(14, b"\x00") == ErrorCode.ACCESS  # a gap in the table
    assert s.write(116, b"\x00\x00") == ErrorCode.DATA_LENGTH  # half a field
    assert s.write(64, b"\x02") == ErrorCode.DATA_RANGE
    assert s.write(116, u32(5000)) == ErrorCode.DATA_LIMIT  # outside position limits (mode 3)
    assert s.write(112, u32(2000)) == ErrorCode.DATA_LIMIT  # above Velocity Limit
    assert s.write(11, b"\x02") == ErrorCode.DATA_RANGE  # no such mode
    assert s.write(11, b"\x04") == ErrorCode.NONE
    assert s.write(116, u32(-9000)) == ErrorCode.NONE  # extended mode allows multi-turn
    s.write(64, b"\x01")
    assert s.write(11, b"\x03") == ErrorCode.ACCESS  # EEPROM locked while torque is on
    assert s.read(660, 4)[0] == ErrorCode.ACCESS  # past the end
    assert s.read(0, 0)[0] == ErrorCode.DATA_LENGTH
    err, block = s.read(0, 147)  # a span with gaps reads as one block
    assert err == ErrorCode.NONE and int.from_bytes(block[0:2], "little") == 1060


def test_hardware_error_shuts_down_until_reboot(servo):
    s, clock = servo
    s.write(11, b"\x04")
    s.write(64, b"\x01")
    s.set_hardware_error(HardwareError.OVERLOAD)
    assert s.table[64] == 0 and s.hardware_error == HardwareError.OVERLOAD
    s.write(64, b"\x01")
    assert s.table[64] == 0  # a shutdown holds until reboot
    s.reboot()
    assert s.booting() and s.hardware_error == HardwareError.NONE
    assert s.table[11] == 4  # EEPROM survives
    clock.t += 1.0
    assert not s.booting()


def test_bus_semantics_without_a_pty():
    emu = XL430Emulator([1, 2], pace=False)
    replies = emu.handle(p.parse_packet(p.ping_packet(p.BROADCAST_ID)))
    assert [p.parse_status(r).dxl_id for _, r in replies] == [1, 2]
    emu.handle(p.parse_packet(p.sync_write_packet(116, 4, {1: u32(10), 2: u32(20)})))
    replies = emu.handle(p.parse_packet(p.sync_read_packet(116, 4, [2, 1])))
    got = [(p.parse_status(r).dxl_id, p.parse_status(r).params) for _, r in replies]
    assert got == [(2, u32(20)), (1, u32(10))]
    assert emu.handle(p.parse_packet(p.write_packet(p.BROADCAST_ID, 65, b"\x01"))) == []
    assert emu.servo(1).table[65] == 1 and emu.servo(2).table[65] == 1
    # a status return level of 1 answers reads and pings only
    emu.handle(p.parse_packet(p.write_packet(1, 68, b"\x01")))
    assert emu.handle(p.parse_packet(p.write_packet(1, 65, b"\x00"))) == []
    assert len(emu.handle(p.parse_packet(p.read_packet(1, 65, 1)))) == 1
    unknown = emu.handle(p.parse_packet(p.build_packet(2, p.Instruction.BULK_WRITE, b"")))
    assert p.parse_status(unknown[0][1]).error == ErrorCode.INSTRUCTION
    # ID change moves the servo on the bus
    emu.handle(p.parse_packet(p.write_packet(2, 7, b"\x05")))
    assert sorted(emu.servos) == [1, 5]


def test_faults_are_injected_and_counted():
    emu = XL430Emulator([1], pace=False, seed=3)
    ping = p.parse_packet(p.ping_packet(1))
    emu.inject(1, drop_replies=1, corrupt_crc=1, error_replies=1,
               error_code=ErrorCode.DATA_RANGE)
    assert emu.handle(ping) == []
    reply = emu.handle(ping)[0][1]
    assert p.crc16(reply[:-2]) != int.from_bytes(reply[-2:], "little")
    assert emu.handle(ping) != [] and emu.counters["dropped"] == 1
    assert p.parse_status(emu.handle(ping)[0][1]).ok
    emu.servo(1).set_hardware_error(HardwareError.OVERHEATING)
    assert p.parse_status(emu.handle(ping)[0][1]).hardware_alert


def test_cli_prints_pty_path_and_serves_until_interrupted():
    proc = subprocess.Popen([sys.executable, "-m", "colloc.apps.cli", "emulate", "xl430", "--ids",
                             "3,4", "--no-pace"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/") and os.path.exists(path)
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        try:
            tty.setraw(fd)
            os.write(fd, p.ping_packet(4))
            parser = p.PacketParser(status_only=True)
            packet = None
            deadline = time.monotonic() + 10.0
            while packet is None and time.monotonic() < deadline:
                if select.select([fd], [], [], 0.1)[0]:
                    parser.feed(os.read(fd, 64))
                packet = parser.next_packet()
            assert packet is not None, "emulator did not answer the ping"
            assert packet.dxl_id == 4 and p.as_status(packet).params[:2] == b"\x24\x04"
        finally:
            os.close(fd)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_random_instruction_packets_never_break_the_emulator():
    rng = random.Random(7)
    emu = XL430Emulator([1, 2], pace=False, reboot_time_s=0.0)
    instructions = [int(i) for i in p.Instruction] + [0x00, 0x7F, 0xFF]
    for _ in range(5000):
        target = rng.choice([1, 2, 3, p.BROADCAST_ID])
        inst = rng.choice(instructions)
        if rng.random() < 0.5:
            params = rng.randbytes(rng.randint(0, 12))
        else:  # plausible address/length pairs hit the real table logic more often
            addr = rng.choice([0, 7, 11, 64, 112, 116, 122, 132, 168, 224, 634, 660, 700])
            params = addr.to_bytes(2, "little") + rng.randbytes(rng.randint(0, 8))
        packet = p.parse_packet(p.build_packet(target, inst, params))
        for delay_s, reply in emu.handle(packet):
            status = p.parse_status(reply)
            assert delay_s >= 0 and status.dxl_id in emu.servos


def test_reg_write_action_clear_and_factory_reset():
    clock = Clock()
    emu = XL430Emulator([1, 2], pace=False, clock=clock, reboot_time_s=0.0)

    def run(dxl_id, inst, params=b""):
        return emu.handle(p.parse_packet(p.build_packet(dxl_id, inst, params)))

    # Reg Write holds the value until a (broadcast) Action
    for dxl_id in (1, 2):
        assert p.parse_status(run(dxl_id, p.Instruction.REG_WRITE, b"\x41\x00\x01")[0][1]).ok
    assert emu.servo(1).table[65] == 0 and emu.servo(1).table[69] == 1
    assert run(p.BROADCAST_ID, p.Instruction.ACTION) == []
    assert emu.servo(1).table[65] == emu.servo(2).table[65] == 1 and emu.servo(2).table[69] == 0
    assert p.parse_status(run(1, p.Instruction.ACTION)[0][1]).error == ErrorCode.INSTRUCTION
    # Clear folds a multi-turn position into one revolution
    s = emu.servo(1)
    s.write(11, b"\x04")
    s.write(64, b"\x01")
    s.write(112, u32(0))
    s.write(116, u32(9000))
    assert p.parse_status(run(1, p.Instruction.CLEAR, b"\x01DXL\x22")[0][1]).error == \
        ErrorCode.RESULT_FAIL  # still moving (no time has passed)
    clock.t += 5.0
    assert s.position_counts == 9000
    assert p.parse_status(run(1, p.Instruction.CLEAR, b"\x01DXL\x22")[0][1]).ok
    assert s.position_counts == 9000 % 4096
    # Factory reset keeping the ID
    s.write(64, b"\x00")
    s.write(9, b"\x00")
    assert p.parse_status(run(1, p.Instruction.FACTORY_RESET, b"\x01")[0][1]).ok
    assert s.table[9] == 250 and s.table[11] == 3 and s.dxl_id == 1
    assert run(p.BROADCAST_ID, p.Instruction.FACTORY_RESET, b"\xff") == []
