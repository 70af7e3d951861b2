"""What the firmware's sources must say, checked without building them: no
16-bit Timer1 write outside an atomic block, a pin map that leaves the SPI
pins free and matches the wiring table of docs/firmware.md, and the settings
the emulator and the host share with board_config.h."""

from __future__ import annotations

import re

import pytest
from fil_helpers import FIRMWARE_DIR, REPO

from echodrive.firmware_bridge.device.config import FIRMWARE_VERSION, MAX_HELD_SWEEPS
from echodrive.firmware_bridge.wire import DEFAULT_BAUD

SRC = FIRMWARE_DIR / "src"
#: Timer1's registers that go through the AVR's shared TEMP byte ("Accessing 16-bit Registers").
TIMER1_WRITE = re.compile(r"\b(?:OCR1A|OCR1B|ICR1|TCNT1)[HL]?\s*(?:[|&^+-]?=)(?!=)")


def _code(text: str) -> str:
    """C source with its comments blanked (offsets kept)."""
    return re.sub(r"/\*.*?\*/|//[^\n]*", lambda m: re.sub(r"[^\n]", " ", m[0]), text, flags=re.S)


def unguarded_timer1_writes(text: str) -> list[int]:
    """Line numbers of Timer1 16-bit register writes outside every ATOMIC_BLOCK body."""
    code = _code(text)
    blocks = []
    for m in re.finditer(r"\bATOMIC_BLOCK\s*\([^)]*\)\s*\{", code):
        depth, i = 1, m.end()
        while depth:
            depth += {"{": 1, "}": -1}.get(code[i], 0)
            i += 1
        blocks.append((m.end(), i))
    return [
        code.count("\n", 0, w.start()) + 1
        for w in TIMER1_WRITE.finditer(code)
        if not any(a <= w.start() < b for a, b in blocks)
    ]


def test_no_timer1_16_bit_register_write_is_outside_an_atomic_block() -> None:
    writes = 0
    for path in sorted(SRC.glob("*.c")):
        text = path.read_text()
        writes += len(TIMER1_WRITE.findall(_code(text)))
        assert unguarded_timer1_writes(text) == [], path.name
    assert writes >= 4  # OCR1A, OCR1B, ICR1, TCNT1: the check sees them


def test_the_check_flags_a_write_outside_the_block() -> None:
    guarded = "void f(void)\n{\n    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)\n    {\n        OCR1A = 3;\n    }\n}\n"
    assert unguarded_timer1_writes(guarded) == []
    assert unguarded_timer1_writes(guarded.replace("ATOMIC_BLOCK(ATOMIC_RESTORESTATE)", "")) == [5]
    assert unguarded_timer1_writes("x = 1; /* OCR1B = 2; */ TCNT1H = 0; if (ICR1 == 3) {}") == [1]


def _pins() -> dict[str, tuple[str, int]]:
    """ED_PIN_* of board_config.h: name -> (port letter, bit)."""
    text = (SRC / "board_config.h").read_text()
    found = re.findall(r"#define (ED_PIN_\w+) ED_PIN\(([BCD]), (\d)\)", text)
    return {name: (port, int(bit)) for name, port, bit in found}


def test_the_pin_map_uses_each_pin_once_and_leaves_the_uart_and_spi_pins_free() -> None:
    pins = _pins()
    assert len(pins) == 3 + 7 + 4 + 1  # triggers, echoes, motor PWM and DIR, LED
    assert len(set(pins.values())) == len(pins)
    taken = set(pins.values())
    # PD0/PD1 the UART; PB3 MOSI (D11), PB4 MISO (D12), PB5 SCK (D13) for an MCP2515.
    assert not taken & {("D", 0), ("D", 1), ("B", 3), ("B", 4), ("B", 5)}
    assert (pins["ED_PIN_MOTOR_L_PWM"], pins["ED_PIN_MOTOR_R_PWM"]) == (("B", 1), ("B", 2))


#: Wiring-table rows of docs/firmware.md -> the board_config.h pin they show.
DOC_ROWS = {
    "TRIG slot A": "ED_PIN_TRIG_A", "TRIG slot B": "ED_PIN_TRIG_B", "TRIG slot C": "ED_PIN_TRIG_C",
    **{f"ECHO {i}": f"ED_PIN_ECHO{i}" for i in range(7)},
    "Left motor PWM": "ED_PIN_MOTOR_L_PWM", "Left motor DIR": "ED_PIN_MOTOR_L_DIR",
    "Right motor PWM": "ED_PIN_MOTOR_R_PWM", "Right motor DIR": "ED_PIN_MOTOR_R_DIR",
    "LED": "ED_PIN_LED",
}  # fmt: skip


def test_the_wiring_table_in_docs_shows_the_pins_of_board_config() -> None:
    doc = (REPO / "docs" / "firmware.md").read_text()
    table = doc[doc.index("## Wiring") :].split("\n\n")[1]
    shown = {}
    for row in table.splitlines()[2:]:
        signal, avr = (cell.strip() for cell in row.strip("|").split("|")[:2])
        label = next((k for k in DOC_ROWS if signal.startswith(k)), None)
        if label:
            shown[DOC_ROWS[label]] = avr.split()[0]
    pins = _pins()
    assert shown == {name: f"P{port}{bit}" for name, (port, bit) in pins.items()}
    free = next(row for row in table.splitlines() if row.startswith("| free"))
    assert all(pin in free for pin in ("PB3", "PB4", "PB5"))


def _define(header: str, name: str) -> int:
    text = (SRC / header).read_text()
    return int(re.search(rf"#define {name} (0x[0-9A-Fa-f]+|\d+)U?L?", text)[1], 0)


@pytest.mark.parametrize(
    ("header", "name", "python"),
    [
        ("board_config.h", "ED_MAX_HELD_SWEEPS", MAX_HELD_SWEEPS),
        ("board_config.h", "ED_UART_BAUD", DEFAULT_BAUD),
        ("device.h", "ED_FIRMWARE_VERSION", FIRMWARE_VERSION),
    ],
)
def test_the_emulator_and_the_host_share_the_firmwares_settings(header, name, python) -> None:
    assert _define(header, name) == python


def test_the_reversal_dead_time_is_in_its_range() -> None:
    assert 50 <= _define("board_config.h", "ED_REVERSE_DEAD_TIME_MS") <= 100  # [ms]
