"""Fuzz the record readers: damaged real files and random text.

The contract under test: :func:`load_record` either returns a valid
:class:`QuakeRecord` (finite float64 components of equal length, positive dt,
JSON-serialisable header) or raises :class:`RecordError` whose message names
a file.  Any other exception type, or a hang, fails.  Hypothesis runs
derandomized so the examples are the same on every run.
"""
from __future__ import annotations

import itertools
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quake_addon.errors import RecordError
from quake_addon.seismic.readers import FORMATS, load_record
from quake_addon.seismic.record import QuakeRecord

DATA = Path(__file__).parent / "data" / "quakes"
K = DATA / "knet_kiknet"
P = DATA / "peer_at2"


def _csv_bytes() -> bytes:
    t = np.arange(400) * 0.01
    rows = "\n".join(f"{x:.2f},{np.sin(x):.5f},{np.cos(x):.5f},{0.1 * x:.5f}" for x in t)
    return ("# synthetic record\ntime_s,ns_gal,ew_gal,ud_gal\n" + rows + "\n").encode()


#: name -> ({file name: bytes}, what to pass to load_record: file names or a stem)
SETS = {
    "knet": ({f"AOM0011801241951.{e}": (K / f"AOM0011801241951.{e}").read_bytes()
              for e in ("NS", "EW", "UD")}, ["AOM0011801241951"]),
    "kiknet": ({f"NGNH311106302345.{e}": (K / f"NGNH311106302345.{e}").read_bytes()
                for e in ("NS2", "EW2", "UD2")}, ["NGNH311106302345"]),
    "jma": ({"AA06EA01.csv": (DATA / "jma_csv" / "AA06EA01.csv").read_bytes()}, ["AA06EA01.csv"]),
    "peer": ({n: (P / n).read_bytes() for n in ("Rinaldi228.AT2", "Rinaldi318.AT2", "RinaldiUP.AT2")},
             ["Rinaldi228.AT2", "Rinaldi318.AT2", "RinaldiUP.AT2"]),
    "csv": ({"plain.csv": _csv_bytes()}, ["plain.csv"]),
}

#: pytest-timeout: a reader that hangs fails instead of stalling the suite.
pytestmark = pytest.mark.timeout(120)

FUZZ = settings(derandomize=True, max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

_counter = itertools.count()
_TMP = tempfile.TemporaryDirectory(prefix="quake_fuzz_")


_last: list[Path] = []


def _fresh_dir() -> Path:
    """An empty folder per example; the previous example's is removed (the JMA
    file alone is 600 kB, and there are over a thousand examples)."""
    while _last:
        shutil.rmtree(_last.pop(), ignore_errors=True)
    d = Path(_TMP.name) / str(next(_counter))
    d.mkdir()
    _last.append(d)
    return d


def check_contract(paths, **kw):
    """load_record returns a valid record or raises RecordError naming a file."""
    try:
        rec = load_record(paths, **kw)
    except RecordError as e:
        msg = str(e)
        assert e.path, f"RecordError without a file: {msg!r}"
        assert msg.startswith(e.path)
        return None
    assert isinstance(rec, QuakeRecord)
    for a in (rec.ns, rec.ew, rec.ud):
        assert a.dtype == np.float64 and a.ndim == 1 and len(a) == rec.n_samples
        assert np.all(np.isfinite(a))
    assert rec.dt > 0 and np.isfinite(rec.dt)
    json.dumps(rec.header)
    json.dumps(rec.describe())
    return rec


def mutate(data: bytes, kind: str, pos: int, junk: bytes) -> bytes:
    n = len(data)
    i = pos % max(n, 1)
    if kind == "flip":                    # replace one byte
        return data[:i] + bytes([junk[0] if junk else 0xFF]) + data[i + 1:]
    if kind == "bitflip":
        return data[:i] + bytes([data[i] ^ (1 << (pos % 8))]) + data[i + 1:] if n else data
    if kind == "truncate":
        return data[:i]
    if kind == "insert":
        return data[:i] + junk + data[i:]
    if kind == "delete_range":
        return data[:i] + data[i + 1 + len(junk) * 7:]
    lines = data.split(b"\n")
    j = pos % len(lines)
    if kind == "delete_line":
        del lines[j]
    elif kind == "dup_line":
        lines.insert(j, lines[j])
    elif kind == "replace_line":
        lines[j] = junk
    elif kind == "swap_lines":
        k = (j + 1 + len(junk)) % len(lines)
        lines[j], lines[k] = lines[k], lines[j]
    return b"\n".join(lines)


KINDS = ["flip", "bitflip", "truncate", "insert", "delete_range", "delete_line",
         "dup_line", "replace_line", "swap_lines"]


def _write_set(name, target: int, data: bytes | None):
    files, args = SETS[name]
    d = _fresh_dir()
    for i, (fname, content) in enumerate(files.items()):
        (d / fname).write_bytes(data if (i == target and data is not None) else content)
    return d, [str(d / a) for a in args]


@FUZZ
@given(name=st.sampled_from(sorted(SETS)), which=st.integers(0, 2), kind=st.sampled_from(KINDS),
       pos=st.integers(0, 2 ** 31), near_header=st.booleans(),
       junk=st.one_of(st.binary(min_size=0, max_size=12),
                      st.text(alphabet="0123456789 .,-+eE\tNSEWUDHzgal()/=:", max_size=12).map(str.encode)))
def test_mutated_real_files(name, which, kind, pos, near_header, junk):
    files, _ = SETS[name]
    target = which % len(files)
    original = list(files.values())[target]
    if near_header:                        # most interesting damage is in the first lines
        if kind in ("delete_line", "dup_line", "replace_line", "swap_lines"):
            pos = pos % 20
        else:
            pos = pos % 1500
    damaged = mutate(original, kind, pos, junk)
    _, paths = _write_set(name, target, damaged)
    check_contract(paths)


@FUZZ
@given(name=st.sampled_from(sorted(SETS)), cut=st.integers(0, 400), which=st.integers(0, 2))
def test_truncated_near_start_and_forced_formats(name, cut, which):
    # Very short prefixes hit every "header ends early" branch; a forced wrong
    # format must be refused cleanly too.
    files, _ = SETS[name]
    target = which % len(files)
    original = list(files.values())[target]
    _, paths = _write_set(name, target, original[:cut])
    check_contract(paths)
    if cut % 7 == 0:
        fmt = FORMATS[cut % len(FORMATS)]
        check_contract(paths, fmt=fmt)


_EXTS = ["", ".csv", ".AT2", ".NS", ".EW2", ".txt", ".dat"]
def _tokens(tokens, max_size):
    """Strings made of whole tokens (st.text wants single characters)."""
    return st.lists(st.sampled_from(tokens), max_size=max_size).map("".join)


_TEXTISH = _tokens(list("0123456789.,-+eE \t\n\r#=:/()HzgalNSEWUDPERTIMObasdf_")
                   + ["nan", "inf", "NPTS=", "DT=", "SITE CODE=", "Origin Time", "Scale Factor",
                      "\u3042", "\x00", "\ufeff"], 400)


@FUZZ
@given(content=st.one_of(st.binary(max_size=300), _TEXTISH.map(lambda s: s.encode("utf-8")),
                         _TEXTISH.map(lambda s: s.encode("cp932", errors="replace"))),
       ext=st.sampled_from(_EXTS), fmt=st.sampled_from([None] + list(FORMATS)))
def test_random_files(content, ext, fmt):
    d = _fresh_dir()
    p = d / f"random{ext}"
    p.write_bytes(content)
    check_contract([str(p)], fmt=fmt)


_VALUE = _tokens(list("0123456789./-+ :()eE") + ["gal", "Hz", "nan", "N-S", "E-W"], 30)


@FUZZ
@given(key_index=st.integers(0, 16), value=_VALUE, which=st.integers(0, 2))
def test_knet_random_header_values(key_index, value, which):
    # Keep the key, randomise the value: reaches every value parser.
    files, _ = SETS["knet"]
    names = list(files)
    lines = files[names[which]].split(b"\n")
    lines[key_index] = lines[key_index][:18] + value.encode()
    _, paths = _write_set("knet", which, b"\n".join(lines))
    check_contract(paths)


@FUZZ
@given(line=st.integers(0, 6), value=_VALUE)
def test_jma_random_header_values(line, value):
    data = SETS["jma"][0]["AA06EA01.csv"]
    lines = data.split(b"\r\n")
    head = lines[line]
    k = head.find(b"=")
    lines[line] = (head[:k + 1] if k >= 0 else b"") + value.encode()
    _, paths = _write_set("jma", 0, b"\r\n".join(lines))
    check_contract(paths)


@FUZZ
@given(line=st.integers(0, 3), value=_tokens(
    list("0123456789., -=") + ["NPTS", "DT", "SEC", "UP", "G", "UNITS OF", "ACCELERATION", "VELOCITY"], 60), which=st.integers(0, 2))
def test_peer_random_header_values(line, value, which):
    files, _ = SETS["peer"]
    names = list(files)
    lines = files[names[which]].split(b"\n")
    lines[line] = value.encode()
    _, paths = _write_set("peer", which, b"\n".join(lines))
    check_contract(paths)
    check_contract(paths, axes=["NS", "EW", "UD"])


@FUZZ
@given(rows=st.lists(st.tuples(*[st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                           st.sampled_from(["", "x", "1e999", "--1"]))] * 4),
                     min_size=0, max_size=60),
       header=st.sampled_from(["", "time,ns,ew,ud\n", "t_s,ns_m_s2,ew_g,ud_gal\n", "time,ns,ns,ud\n",
                               "# c\n", "time;ns;ew;ud\n"]),
       sep=st.sampled_from([",", ";", "\t", " "]))
def test_random_plain_csv(rows, header, sep):
    d = _fresh_dir()
    p = d / "r.csv"
    p.write_text(header + "\n".join(sep.join(str(v) for v in r) for r in rows))
    check_contract([str(p)])
