"""The official DynamixelSDK (PortHandler + PacketHandler(2.0)) against our emulator on a pty.

This checks the emulator against the vendor's own protocol implementation, not against ours.
"""

import time

import pytest

dxl = pytest.importorskip("dynamixel_sdk")

from colloc.drivers.emulate import XL430Emulator  # noqa: E402

ADDR_TORQUE_ENABLE = 64
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_MOVING = 122
ADDR_PRESENT_POSITION = 132


@pytest.fixture
def sdk(monkeypatch):
    # The SDK budgets 2 x LATENCY_TIMER (16 ms, the FTDI default) per reply; its docs say to
    # match the adapter. Our "adapter" is a thread on a shared 2-core CI box: allow 100 ms.
    monkeypatch.setattr(dxl.port_handler, "LATENCY_TIMER", 100)
    with XL430Emulator([1, 2], 57600) as emu:
        port = dxl.PortHandler(emu.port_path)
        assert port.openPort() and port.setBaudRate(57600)
        try:
            yield emu, port, dxl.PacketHandler(2.0)
        finally:
            port.closePort()


def ok(result, error=0):
    assert result == dxl.COMM_SUCCESS, f"comm result {result}"
    assert error == 0, f"servo error {error}"


def test_ping_and_read_present_position(sdk):
    _, port, ph = sdk
    model, result, error = ph.ping(port, 1)
    ok(result, error)
    assert model == 1060
    position, result, error = ph.read4ByteTxRx(port, 1, ADDR_PRESENT_POSITION)
    ok(result, error)
    assert position == 2048


def test_write_goal_and_watch_it_move_at_profile_velocity(sdk):
    _, port, ph = sdk
    ok(*ph.write1ByteTxRx(port, 1, ADDR_TORQUE_ENABLE, 1))
    ok(*ph.write4ByteTxRx(port, 1, ADDR_PROFILE_VELOCITY, 100))
    t0 = time.monotonic()
    ok(*ph.write4ByteTxRx(port, 1, ADDR_GOAL_POSITION, 3048))
    samples = []
    while time.monotonic() - t0 < 3.0:
        position, result, error = ph.read4ByteTxRx(port, 1, ADDR_PRESENT_POSITION)
        ok(result, error)
        moving, result, error = ph.read1ByteTxRx(port, 1, ADDR_MOVING)
        ok(result, error)
        samples.append((time.monotonic() - t0, position, moving))
        if not moving:
            break
        time.sleep(0.05)
    speed = 100 * 0.229 / 60 * 4096  # counts per second at Profile Velocity 100
    assert samples[-1][2] == 0, "never stopped"
    final, result, error = ph.read4ByteTxRx(port, 1, ADDR_PRESENT_POSITION)
    ok(result, error)
    assert final == 3048  # read after Moving went 0 (the last sample's position came before)
    moving = [(t, pos) for t, pos, m in samples if m]
    assert len(moving) >= 3 and all(a[1] < b[1] for a, b in zip(moving, moving[1:], strict=False))
    (ta, pa), (tb, pb) = moving[0], moving[-1]
    # the rate between two reads, with slack for the reads' own latency
    assert 0.7 * speed < (pb - pa) / (tb - ta) < 1.3 * speed
    assert samples[-1][0] >= 1000 / speed * 0.9  # no faster than the profile allows


def test_sync_read_and_write_with_group_helpers(sdk):
    _, port, ph = sdk
    writer = dxl.GroupSyncWrite(port, ph, ADDR_GOAL_POSITION, 4)
    for dxl_id, goal in ((1, 1111), (2, 2222)):
        assert writer.addParam(dxl_id, list(goal.to_bytes(4, "little")))
    ok(writer.txPacket())
    reader = dxl.GroupSyncRead(port, ph, ADDR_GOAL_POSITION, 4)
    assert reader.addParam(1) and reader.addParam(2)
    ok(reader.txRxPacket())
    assert reader.getData(1, ADDR_GOAL_POSITION, 4) == 1111
    assert reader.getData(2, ADDR_GOAL_POSITION, 4) == 2222


def test_broadcast_ping_and_reboot(sdk):
    emu, port, ph = sdk
    found, result = ph.broadcastPing(port)
    ok(result)
    assert sorted(found) == [1, 2] and found[1][0] == 1060
    emu.servo(2).table[64] = 1
    ok(*ph.reboot(port, 2))
    time.sleep(0.1)
    torque, result, error = ph.read1ByteTxRx(port, 2, ADDR_TORQUE_ENABLE)
    ok(result, error)
    assert torque == 0


def test_unstuffed_sdk_packet_is_accepted(sdk):
    # Goal Position -131073 is FF FF FD FF on the wire: the SDK sends it unstuffed (its
    # addStuffing result is dropped), the emulator's reply stuffs it and the SDK unstuffs that
    emu, port, ph = sdk
    ok(*ph.write1ByteTxRx(port, 1, 11, 4))  # extended position mode allows negative goals
    goal = -131073
    assert goal.to_bytes(4, "little", signed=True) == b"\xff\xff\xfd\xff"
    ok(*ph.write4ByteTxRx(port, 1, ADDR_GOAL_POSITION, goal))
    assert emu.servo(1).table[116:120] == b"\xff\xff\xfd\xff"
    value, result, error = ph.read4ByteTxRx(port, 1, ADDR_GOAL_POSITION)
    ok(result, error)
    assert value == goal & 0xFFFFFFFF


def test_reg_write_action_and_clear_multi_turn(sdk):
    emu, port, ph = sdk
    ok(*ph.write1ByteTxRx(port, 1, 11, 4))  # extended position mode
    ok(*ph.write1ByteTxRx(port, 1, ADDR_TORQUE_ENABLE, 1))
    ok(*ph.regWriteTxRx(port, 1, ADDR_GOAL_POSITION, 4, list((2148).to_bytes(4, "little"))))
    goal, result, error = ph.read4ByteTxRx(port, 1, ADDR_GOAL_POSITION)
    ok(result, error)
    assert goal == 2048  # registered, not yet applied
    # broadcast, as Action is meant to be used: the SDK never reads a unicast Action's status
    ok(ph.action(port, dxl.BROADCAST_ID))
    goal, result, error = ph.read4ByteTxRx(port, 1, ADDR_GOAL_POSITION)
    ok(result, error)
    assert goal == 2148
    deadline = time.monotonic() + 5.0
    while ph.read1ByteTxRx(port, 1, ADDR_MOVING)[0] and time.monotonic() < deadline:
        time.sleep(0.05)
    ok(*ph.clearMultiTurn(port, 1))
    position, result, error = ph.read4ByteTxRx(port, 1, ADDR_PRESENT_POSITION)
    ok(result, error)
    assert position == 2148


def test_id_change_takes_effect_at_once(sdk):
    # the status reply to the ID write already comes from the new ID, which the SDK (waiting
    # for the old one) discards: a timeout, then the servo answers as the new ID
    _, port, ph = sdk
    result, _ = ph.write1ByteTxRx(port, 1, 7, 5)  # ID register (address 7), EEPROM
    assert result == dxl.COMM_RX_TIMEOUT
    model, result, error = ph.ping(port, 5)
    ok(result, error)
    assert model == 1060
    _, result, _ = ph.ping(port, 1)
    assert result == dxl.COMM_RX_TIMEOUT
