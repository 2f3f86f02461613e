"""The reference firmware of deploy/firmware on a simulated ATmega328P (simavr), for tests:
:func:`build_firmware` makes the firmware and the harness, :class:`SimulatedBoard` runs them
with the board's UART on a pseudo-terminal, and :func:`outputs` reads its motor pins;
:func:`build_bootloader` makes an Uno's bootloader, for a board that ``make flash`` uploads to."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parents[1] / "deploy" / "firmware"
# the Uno's bootloader, as Debian's arduino-core-avr package ships its source
OPTIBOOT = Path("/usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot/optiboot.c")
PD7, PB0, PB1, PB2 = 0x80, 0x01, 0x02, 0x04
COM0A1, COM0B1 = 0x80, 0x20


def avr_tools_missing() -> str:
    """'' when the firmware can be built and simulated here, else what is missing."""
    if shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists():
        return "needs gcc-avr, avr-libc, libsimavr-dev and libsimavrparts1 (Debian packages)"
    return ""


def bootloader_missing() -> str:
    """'' when an Uno's bootloader can be built here and avrdude can upload through it."""
    if avr_tools_missing() or shutil.which("avrdude") is None or not OPTIBOOT.exists():
        return "needs avrdude and arduino-core-avr (Debian packages) besides the firmware's"
    return ""


def build_bootloader(out: Path) -> Path:
    """optiboot for the ATmega328P at 16 MHz and 115200 baud, as the atmega328 target of its
    Makefile builds it but without the start-up LED flashes: with Debian's avr-gcc 5.4 those
    make it 532 bytes, past the Uno's 512-byte boot section (the hex the package ships has
    the same overflow: records past the end of the flash, which the harness refuses).
    Returns the Intel hex file."""
    out.mkdir(parents=True, exist_ok=True)
    elf, hex_ = out / "optiboot_atmega328.elf", out / "optiboot_atmega328.hex"
    subprocess.run(["avr-gcc", "-Wall", "-Os", "-fno-inline-small-functions", "-fno-split-wide-types", "-mshort-calls",
                    "-mmcu=atmega328p", "-DF_CPU=16000000L", "-DLED_START_FLASHES=0", "-DBAUD_RATE=115200",
                    "-Wl,--section-start=.text=0x7e00", "-Wl,--section-start=.version=0x7ffe", "-Wl,--relax",
                    "-Wl,--gc-sections", "-nostartfiles", "-nostdlib", "-o", str(elf), str(OPTIBOOT)],
                   check=True, capture_output=True, timeout=120)
    subprocess.run(["avr-objcopy", "-j", ".text", "-j", ".data", "-j", ".version", "--set-section-flags",
                    ".version=alloc,load", "-O", "ihex", str(elf), str(hex_)], check=True, capture_output=True, timeout=60)
    return hex_


def build_firmware(out: Path, **defines) -> Path:
    """Build the firmware (with make variables ``defines``, e.g. DEAD_BAND=30) and the
    harness into ``out``; returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), f"OUT={out}", *(f"{k}={v}" for k, v in defines.items()),
                    "all", "sim"], check=True, capture_output=True, timeout=120)
    return out


class SimulatedBoard:
    """The firmware running in the simavr harness; ``states`` are its motor outputs
    (sim_us, OCR0A, OCR0B, TCCR0A, PORTB, PORTD) after every change. With ``bootloader``
    (a hex file) the board's flash holds only that, and it is held in reset until
    :meth:`reset_when_opened`, then waits in the bootloader for an upload (optiboot: 1 s)."""

    def __init__(self, build: Path, bootloader: Path | None = None):
        image = ["--bootloader", str(bootloader)] if bootloader else [str(build / "zflock_motor.elf")]
        self.proc = subprocess.Popen([str(build / "zflock_motor_sim"), *image],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.states: list[tuple[int, ...]] = []
        self._pty: list[str] = []
        self._changed = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()
        with self._changed:
            assert self._changed.wait_for(lambda: self._pty, timeout=10), "the harness made no pty"
        self.path = self._pty[0]

    def _read(self) -> None:
        for line in self.proc.stdout:
            words = line.split()
            with self._changed:
                if words[:1] == ["pty"]:
                    self._pty.append(words[1])
                elif words[:1] == ["out"]:
                    self.states.append(tuple(int(w) for w in words[1:]))
                self._changed.notify_all()

    def settled(self, predicate, timeout: float = 5.0) -> tuple[int, ...]:
        """The first output state for which ``predicate(state)`` holds, once the firmware
        has finished writing its registers (no further change within 50 us of it)."""
        def found():
            for k, s in enumerate(self.states):
                later = self.states[k + 1:]
                if predicate(s) and (not later or later[0][0] - s[0] > 50):
                    return s
            return None
        with self._changed:
            assert self._changed.wait_for(found, timeout=timeout), f"no such state in {self.states[-6:]}"
            return found()

    def reset_when_opened(self, opener: subprocess.Popen, timeout: float = 30.0) -> None:
        """A bootloader board's reset (the DTR pulse of an Uno's USB port) as soon as
        ``opener`` or a process it started has the board's terminal open."""
        deadline = time.monotonic() + timeout
        while not self._opened_by(opener.pid):
            assert opener.poll() is None and time.monotonic() < deadline, "the terminal was never opened"
            time.sleep(0.002)
        self.proc.stdin.write("reset\n")
        self.proc.stdin.flush()

    def _opened_by(self, root: int) -> bool:
        """Whether process ``root`` or one of its descendants holds the terminal open."""
        pids, found = [root], False
        while pids and not found:
            pid = pids.pop()
            try:
                found = any(os.readlink(fd) == self.path for fd in Path(f"/proc/{pid}/fd").iterdir())
                pids += Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            except OSError:  # the process is gone, or one of its descriptors closed under us
                continue
        return found

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()



def outputs(state: tuple[int, ...]) -> dict:
    """Duty (0..255, 0 when the timer is off the pin) and direction pins of a board state."""
    _, ocr0a, ocr0b, tccr0a, portb, portd = state
    return {"left": ocr0a if tccr0a & COM0A1 else 0, "right": ocr0b if tccr0a & COM0B1 else 0,
            "left_fwd": bool(portd & PD7), "left_back": bool(portb & PB1),
            "right_fwd": bool(portb & PB0), "right_back": bool(portb & PB2)}
