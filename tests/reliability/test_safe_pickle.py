"""The restricted unpickler: plain data loads, anything that could run code is refused unrun."""

from __future__ import annotations

import builtins
import copyreg
import os
import pickle
import struct
import subprocess

import pytest

from curate.safe_pickle import BadPickleError, UnsafePickleError, safe_load, safe_loads

REFS = [
    {
        "ref_id": 1,
        "ann_id": 101,
        "image_id": 1,
        "split": "testA",
        "sent_ids": [7, 8],
        "sentences": [{"raw": "Man, left!", "sent": "man left", "tokens": ["man", "left"], "sent_id": 7}],
        "box": (1.5, 2.0),
        "flags": {True, None},
        "blob": b"\x00\xff",
    }
]


def py2_dumps(obj) -> bytes:
    """A protocol-2 pickle as Python 2 wrote it: ``bytes`` become Python 2 ``str`` (BINSTRING)."""

    def enc(o) -> bytes:
        if isinstance(o, bytes):
            return (b"U" + bytes([len(o)]) if len(o) < 256 else b"T" + struct.pack("<I", len(o))) + o
        if isinstance(o, str):
            raw = o.encode("utf-8")
            return b"X" + struct.pack("<I", len(raw)) + raw
        if isinstance(o, bool):
            return b"\x88" if o else b"\x89"
        if isinstance(o, int):
            return b"J" + struct.pack("<i", o)
        if isinstance(o, list):
            return b"](" + b"".join(enc(v) for v in o) + b"e"
        if isinstance(o, dict):
            return b"}(" + b"".join(enc(k) + enc(v) for k, v in o.items()) + b"u"
        raise TypeError(type(o))

    return b"\x80\x02" + enc(obj) + b"."


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_plain_data_loads_in_every_protocol(protocol):
    data = [{k: v for k, v in REFS[0].items() if protocol >= 4 or k != "flags"}]
    if protocol < 3:  # protocol 0-2 write bytes as a call to _codecs.encode: refused below
        data[0].pop("blob")
    assert safe_loads(pickle.dumps(data, protocol=protocol)) == data


class _OpenFile:
    """Unpickling this creates a file: the side effect that must never happen."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (builtins.open, (str(self.path), "w"))


class _Eval:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (builtins.eval, (f"open({str(self.path)!r}, 'w')",))


class _Popen:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (subprocess.Popen, (["touch", str(self.path)],))


class _System:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


@pytest.mark.parametrize("payload", [_OpenFile, _Eval, _Popen, _System])
@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_malicious_pickle_is_refused_without_running(tmp_path, payload, protocol):
    marker = tmp_path / "pwned"
    # nested inside ordinary data, as an attacker would hide it in a refs file
    evil = pickle.dumps([{"ref_id": 1, "sentences": [{"sent": payload(marker)}]}], protocol=protocol)
    with pytest.raises(UnsafePickleError, match=r"refers to the global '\w+\.\w+'"):
        safe_loads(evil)
    assert not marker.exists()


def test_payload_really_would_run_with_plain_pickle(tmp_path):
    # guards the test above: the payload does create the marker when loaded the unsafe way
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps([_OpenFile(marker)], protocol=2))[0].close()
    assert marker.exists()


@pytest.mark.parametrize(
    "raw",
    [
        b"cos\nsystem\n(S'echo hi'\ntR.",  # GLOBAL + REDUCE, protocol 0 by hand
        b"(S'echo hi'\nios\nsystem\n.",  # INST
        b"\x80\x04\x8c\x02os\x8c\x06system\x93.",  # STACK_GLOBAL
    ],
)
def test_handwritten_globals_are_refused_and_named(raw):
    with pytest.raises(UnsafePickleError, match=r"'os\.system'"):
        safe_loads(raw)


def test_persistent_ids_are_refused():
    with pytest.raises(UnsafePickleError, match="persistent id"):
        safe_loads(b"P1\n.")


def test_cached_extension_codes_cannot_bypass_find_class():
    # the C unpickler answers a cached EXT code without asking find_class: fill that cache, then try
    code = 0xF1
    copyreg.add_extension("os", "getcwd", code)
    try:
        raw = b"\x80\x02\x82" + bytes([code]) + b"."
        assert pickle.loads(raw) is os.getcwd  # now cached
        with pytest.raises(UnsafePickleError):
            safe_loads(raw)
    finally:
        copyreg.remove_extension("os", "getcwd", code)
        copyreg.clear_extension_cache()


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"not a pickle at all",
        pickle.dumps(REFS, protocol=2)[:-7],
        b"\x80\x02]q\x00(K\x01",
        bytes(range(200, 256)) * 2,  # fixed garbage: random params break xdist collection
    ],
)
def test_garbage_and_truncated_bytes_fail_with_one_clear_error(raw):
    with pytest.raises(ValueError) as e:
        safe_loads(raw)
    assert isinstance(e.value, BadPickleError | UnsafePickleError)
    assert "\n" not in str(e.value)


def test_python2_strings_fall_back_to_latin1_and_keep_utf8_text():
    raw = py2_dumps(
        [
            {
                b"sent": "caf\u00e9 on the left".encode(),  # py2 str holding UTF-8
                b"raw": b"na\xefve",  # py2 str holding Latin-1
                "tokens": ["\u00fcber"],  # py2 unicode
                b"sent_id": 3,
            }
        ]
    )
    with pytest.raises(UnicodeDecodeError):  # what the default decoding does with it
        pickle.loads(raw)
    (rec,) = safe_loads(raw)
    assert rec == {"sent": "café on the left", "raw": "naïve", "tokens": ["über"], "sent_id": 3}


def test_ascii_python2_pickle_loads_with_the_default_encoding():
    assert safe_loads(py2_dumps({b"split": b"testA", b"ann_id": 5})) == {"split": "testA", "ann_id": 5}


def test_safe_load_reads_a_file(tmp_path):
    p = tmp_path / "refs(unc).p"
    p.write_bytes(pickle.dumps(REFS, protocol=4))
    assert safe_load(p) == REFS
