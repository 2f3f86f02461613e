"""The reference firmware (deploy/firmware) built with avr-gcc and run on a simulated
ATmega328P (simavr, in real time), its UART on a pseudo-terminal that the host's serial body
drives: PWM duty and direction pins for known commands, the stop after 0.1 s of silence,
and lines with a bad checksum ignored; ``make flash`` uploads it with avrdude through an
Uno's bootloader."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from tests.avr_board import (FIRMWARE, OPTIBOOT, SimulatedBoard, avr_tools_missing, bootloader_missing, build_bootloader,
                             build_firmware, outputs)
from zflock.agent.body import GRITSBOT, DiffDriveDriver, SerialLine, format_line, wheel_speeds

TOP_MRAD_S, DEAD_BAND = 20000, 30  # calibration given at build time, as a user would

pytestmark = [pytest.mark.processes, pytest.mark.skipif(bool(avr_tools_missing()), reason=avr_tools_missing())]


def expected_duty(wheel_rad_s: float) -> int:
    """The firmware's integer duty of a wheel speed as the line carries it (3 decimals)."""
    mag = min(abs(round(wheel_rad_s * 1000)), TOP_MRAD_S)
    return 0 if mag == 0 else DEAD_BAND + (255 - DEAD_BAND) * mag // TOP_MRAD_S


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    return build_firmware(tmp_path_factory.mktemp("firmware"), TOP_MRAD_S=f"{TOP_MRAD_S}L", DEAD_BAND=DEAD_BAND)


@pytest.fixture
def board(build):
    b = SimulatedBoard(build)
    yield b
    b.close()


@pytest.mark.parametrize("v, w", [(0.1, 0.0), (0.05, 1.5), (-0.08, -0.5), (0.0, 3.0), (0.5, 0.0)])
def test_known_commands_set_the_duty_and_the_direction_pins(board, v, w):
    driver = DiffDriveDriver(SerialLine(board.path), GRITSBOT)
    left, right = driver.set_velocity(v, w)
    assert (left, right) == wheel_speeds(GRITSBOT, v, w)
    want = {"left": expected_duty(left), "right": expected_duty(right),
            "left_fwd": left > 0, "left_back": left < 0, "right_fwd": right > 0, "right_back": right < 0}
    state = board.settled(lambda s: outputs(s) == want)
    assert outputs(state) == want
    driver.line.close()


def test_the_wheels_stop_by_themselves_0_1_s_after_the_last_valid_line(board):
    line = SerialLine(board.path)
    line.write(format_line(7, (10.0, -10.0)))
    driving = board.settled(lambda s: outputs(s)["left"] > 0)
    stopped = board.settled(lambda s: s[0] > driving[0] and outputs(s)["left"] == outputs(s)["right"] == 0)
    assert not any(outputs(stopped)[k] for k in ("left_fwd", "left_back", "right_fwd", "right_back"))
    # simulated time; the firmware's millisecond clock makes it 100 ms to within one tick
    assert 99_000 <= stopped[0] - driving[0] <= 101_100
    line.close()


def test_a_stop_line_stops_at_once_and_bad_lines_are_ignored(board):
    line = SerialLine(board.path)
    line.write(format_line(1, (8.0, 8.0)))
    driving = board.settled(lambda s: outputs(s)["left"] == expected_duty(8.0))
    good = format_line(2, (-8.0, -8.0))
    for bad in (good.replace(good[-4:-1], b"*00"), b"$W,3,1.000*" + good[-3:], b"W,4,1.000,1.000*00\n",
                b"$" + b"9" * 80 + b"*00\n", b"$W,5,1.0000,1.000*" + good[-3:], b"$X,6*58\n"):
        line.write(bad)
    line.write(format_line(8, None))
    stopped = board.settled(lambda s: s[0] > driving[0] and outputs(s)["left"] == 0)
    # nothing in between: every bad line was ignored, the stop came long before the 0.1 s bound
    between = [s for s in board.states if driving[0] < s[0] < stopped[0]]
    assert all(not outputs(s)["left_back"] for s in between)
    assert stopped[0] - driving[0] < 90_000
    line.close()


def hex_data_bytes(path: Path) -> int:
    """The bytes of flash an Intel hex file writes (its data records)."""
    return sum(int(line[1:3], 16) for line in path.read_text().split() if line[7:9] == "00")


@pytest.mark.skipif(bool(bootloader_missing()), reason=bootloader_missing())
def test_make_flash_uploads_through_the_uno_bootloader_and_the_flashed_board_drives(build, tmp_path):
    """A board with nothing but optiboot in its flash: the guide's ``make flash PORT=...``
    (avrdude, STK500 through the bootloader) writes and verifies every byte of the firmware,
    the bootloader starts it, and it obeys the serial body until its own 0.1 s stop (a
    bootloader that left the watchdog running after its closing watchdog reset would cut
    that short every 16 ms)."""
    board = SimulatedBoard(build, bootloader=build_bootloader(tmp_path / "boot"))
    try:
        make = subprocess.Popen(["make", "-C", str(FIRMWARE), "flash", f"PORT={board.path}", f"OUT={build}"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            board.reset_when_opened(make)  # as an Uno resets when avrdude opens its port
            out, err = make.communicate(timeout=120)
        finally:
            if make.poll() is None:
                make.kill()
                make.wait()
        flash = subprocess.CompletedProcess(make.args, make.returncode, out, err)
        assert flash.returncode == 0, flash.stdout + flash.stderr
        assert "avr-gcc" not in flash.stdout  # the firmware built by the line before, not rebuilt
        written = re.search(r"(\d+) bytes of flash verified", flash.stderr)
        assert written and int(written[1]) == hex_data_bytes(build / "zflock_motor.hex"), flash.stderr
        board.settled(lambda s: s[3] == 3)  # the firmware has started: Timer0 in fast PWM, wheels off
        driver = DiffDriveDriver(SerialLine(board.path), GRITSBOT)
        left, right = driver.set_velocity(0.1, 0.0)
        want = {"left": expected_duty(left), "right": expected_duty(right),
                "left_fwd": True, "left_back": False, "right_fwd": True, "right_back": False}
        driving = board.settled(lambda s: outputs(s) == want)
        # and it runs on: no reset cuts the drive short of the firmware's own 0.1 s stop
        stopped = board.settled(lambda s: s[0] > driving[0] and outputs(s)["left"] == 0)
        assert 99_000 <= stopped[0] - driving[0] <= 101_100
        driver.line.close()
    finally:
        board.close()


def test_a_bootloader_past_the_end_of_the_flash_is_refused(build, tmp_path):
    """A hex whose records reach past 32 KiB (Debian's packaged optiboot does: 532 bytes from
    0x7E00) cannot be a 328P's bootloader: one error line, exit 2."""
    line = ":10800000" + "00" * 16
    record = line + f"{(-sum(bytes.fromhex(line[1:]))) & 0xFF:02X}"
    made = tmp_path / "too_long.hex"
    made.write_text(f"{record}\n:00000001FF\n")
    packaged = OPTIBOOT.with_name("optiboot_atmega328.hex")
    for boot in [made] + ([packaged] if packaged.exists() else []):
        done = subprocess.run([str(build / "zflock_motor_sim"), "--bootloader", str(boot)], capture_output=True,
                              text=True, timeout=30)
        assert done.returncode == 2
        assert done.stderr.strip().splitlines()[-1] == f"error: bootloader {boot}: a record past the end of flash"
