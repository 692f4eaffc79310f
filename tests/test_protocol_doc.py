"""serial_protocol.md cannot drift from protocol.py: its message table and examples are checked."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import gaitlab.serial as p

DOC = Path(p.__file__).with_name("serial_protocol.md")


def _doc_text() -> str:
    return DOC.read_text(encoding="utf-8")


def _table_rows(header_start: str) -> list[list[str]]:
    """Cells of the markdown table whose header line starts with ``header_start``."""
    lines = _doc_text().splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(header_start)]
    assert len(starts) == 1, f"expected exactly one table starting with {header_start!r}"
    rows = []
    for line in lines[starts[0] + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return rows


def _message_rows() -> dict[int, list[str]]:
    rows = _table_rows("| id | name | direction | payload | bytes |")
    by_id = {}
    for row in rows:
        assert len(row) == 6, row
        by_id[int(row[0], 16)] = row
    assert len(by_id) == len(rows), "duplicate message ids in the doc"
    return by_id


def test_doc_lists_exactly_the_messages_of_the_code():
    assert sorted(_message_rows()) == sorted(p.MESSAGE_TYPES)


@pytest.mark.parametrize("type_id", sorted(p.MESSAGE_TYPES))
def test_each_message_row_matches_the_code(type_id):
    cls = p.MESSAGE_TYPES[type_id]
    _, name, direction, payload, size, wire = _message_rows()[type_id]
    assert name == cls.NAME
    assert direction == cls.DIRECTION.value
    assert payload == cls.payload_description()
    assert int(size) == cls.payload_size()
    assert int(wire) == cls.payload_size() + p.FRAME_OVERHEAD
    # Every field name of the code appears in the payload column, in order.
    names = [part.split(":")[0].split("[")[0] for part in payload.split()] if size != "0" else []
    assert names == [name for name, _, _ in cls.LAYOUT]


def test_doc_table_is_the_generated_one():
    assert p.message_table_markdown() in _doc_text()


def test_doc_states_the_crc_parameters_and_check_value():
    text = _doc_text()
    assert "CRC-16/CCITT-FALSE" in text
    assert "0x1021" in text and "0xFFFF" in text
    assert "**0x29B1**" in text
    assert p.crc16_ccitt_false(b"123456789") == 0x29B1


def test_doc_example_frames_decode_to_the_named_messages():
    rows = _table_rows("| frame | body before COBS | on the wire |")
    assert rows
    for label, _, wire in rows:
        data = bytes.fromhex(wire.strip("`").replace(" ", ""))
        decoder = p.FrameDecoder()
        frames = decoder.feed_frames(data)
        assert decoder.stats.rejected == 0, label
        assert len(frames) == 1, label
        first_word = re.match(r"[A-Z_]+", label).group(0)
        assert first_word == frames[0].message.NAME, label
        seq = int(re.search(r"seq (\d+)$", label).group(1))
        assert frames[0].seq == seq, label


def test_doc_states_and_error_codes_match_the_enums():
    text = _doc_text()
    for state in p.State:
        assert f"{state.value} {state.name}" in text
    codes = {int(row[0]): row[1] for row in _table_rows("| code | name | meaning |")}
    assert codes == {code.value: code.name for code in p.ErrorCode}
    bits = {int(row[0]): row[1] for row in _table_rows("| bit | name | kind | effect |")}
    assert bits == {fault.value.bit_length() - 1: fault.name for fault in p.Fault}


def test_doc_angle_unit_matches_the_code():
    assert "2e-4 rad" in _doc_text()
    assert p.ANGLE_LSB == 2e-4


def test_doc_records_the_eleven_protocol_decisions():
    text = _doc_text()
    section = text[text.index("## 11. Decisions") :]
    numbers = re.findall(r"^(\d+)\. \*\*", section, flags=re.MULTILINE)
    assert numbers == [str(i) for i in range(1, 12)]
    assert "half away from zero" in text and "a rejected HELLO, HEARTBEAT or TARGETS" in text
    assert "(HELLO, HEARTBEAT and TARGETS are never answered)" not in text
