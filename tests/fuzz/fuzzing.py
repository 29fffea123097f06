"""What the fuzz tests share: hypothesis profiles, the one allowed failure, mutation strategies.

The only allowed outcomes of a reader given generated input are "parsed" or a `UalprError` whose
message names the file; anything else (another exception, a crash, code run) fails the test.

Profiles (environment variable `UALPR_FUZZ`, cases per test; the unpickler's tests run four
times as many): `fast` (`make test`, a few seconds), `ci` (`.ci/run`: at least 5,000 cases over
the suite), `full` (`make fuzz`: at least 20,000).
`UALPR_FUZZ_EXAMPLES=N` sets the examples per test directly. `CASES` counts the cases run; the
root conftest prints it, and fails the run when `UALPR_FUZZ_MIN_CASES` is not reached.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from ualpr.errors import UalprError

PROFILES = {"fast": 25, "ci": 300, "full": 1150}
CASES: dict[str, int] = {}

_examples = int(os.environ.get("UALPR_FUZZ_EXAMPLES")
                or PROFILES[os.environ.get("UALPR_FUZZ", "fast")])
settings.register_profile(
    "ualpr", max_examples=_examples, deadline=None, database=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.filter_too_much, HealthCheck.large_base_example],
)
settings.load_profile("ualpr")
# The unpickler is the reader that matters most and costs least per case: four times the cases.
UNPICKLER = settings(max_examples=4 * _examples)

WORK = Path(tempfile.mkdtemp(prefix="ualpr-fuzz-"))
atexit.register(shutil.rmtree, WORK, True)  # the scratch files of every case


def count(name: str) -> None:
    CASES[name] = CASES.get(name, 0) + 1


def outcome(name: str, read: Callable[[], Any], culprit: str | Path | None = None,
            counted: bool = True) -> Any:
    """Run `read`: parsed (its result) or a UalprError naming `culprit`; anything else fails.
    `counted=False` for a second reader of the same generated case."""
    if counted:
        count(name)
    try:
        return read()
    except UalprError as exc:
        message = str(exc)
        assert message.strip(), "an empty error message"
        if culprit is not None:
            assert str(culprit) in message, f"the message does not name {culprit}: {message}"
        return exc


def scratch(name: str) -> Path:
    """A fresh, empty folder for one example."""
    folder = WORK / name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


# --------------------------------------------------------------------------- mutations
INTERESTING_TEXT = ["", "0", "-1", "1e400", "-1e400", "nan", "inf", "-inf", "1e308",
                    "12345678901234567890", "9" * 30, "0x10", "1_000", " ", "\t", "\x00",
                    "\u00e9", "\ud800", "\ufeff", "é", "'", '"', ",", ";", "#", "\r", "\n",
                    "-0", "+5", "1.5", ".5", "5.", "1e-400", "TRUE", "None", "[]", "{}"]
INTERESTING_BYTES = [b"\x00", b"\xff", b"\xfe\xff", b"\n", b"\r\n", b"\x80", b"\xc3\x28",
                     b"\xed\xa0\x80", b"\x7f\xff\xff\xff", b"\xff\xff\xff\xff", b"\x00" * 8,
                     b"\xff" * 8, b'"', b","]


@st.composite
def mutated(draw: st.DrawFn, original: bytes, max_edits: int = 4) -> bytes:
    """`original` with a few random edits: flipped, inserted, deleted or repeated bytes,
    interesting byte strings spliced in, or a truncation."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, max_edits))):
        kind = draw(st.sampled_from(["flip", "set", "insert", "delete", "repeat", "splice",
                                     "truncate"]))
        pos = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "flip" and data:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif kind == "set" and data:
            data[pos] = draw(st.integers(0, 255))
        elif kind == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "delete" and data:
            del data[pos:pos + draw(st.integers(1, 16))]
        elif kind == "repeat" and data:
            chunk = data[pos:pos + draw(st.integers(1, 16))]
            data[pos:pos] = chunk * draw(st.integers(1, 4))
        elif kind == "splice":
            data[pos:pos] = draw(st.sampled_from(INTERESTING_BYTES))
        elif kind == "truncate":
            del data[pos:]
    return bytes(data)


def text_cell() -> st.SearchStrategy[str]:
    """A CSV / pose-file field: mostly numbers, sometimes the values readers trip on."""
    return st.one_of(
        st.integers(-10 ** 20, 10 ** 20).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(INTERESTING_TEXT),
        st.text(max_size=6),
    )
