"""rtctl.control.daqpcall: DAQP's C calls on the binding's workspace, and the checks before them.

- the release is the one whose installed RECORD lists the library this process maps, with
  its sha256; any other library (a copy, a file the record does not list, another hash) is
  refused with the reason;
- a layout that is not daqp 0.11's (a workspace pointer that is null, misaligned, unmapped
  or leads elsewhere, or the pointer looked for in the wrong slot of a real daqp.Model)
  gives the reason and no crash (each in a process of its own: a crash would be its exit
  status), and the law then runs on the binding's calls, step for step the same.
"""

import ctypes
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import daqp
import pytest

from rtctl.control import daqpcall
from rtctl.control.daqpcall import NotAttached, loaded_release

ROOT = Path(__file__).resolve().parents[1]


def in_a_process(code: str) -> subprocess.CompletedProcess:
    """``code`` in a Python process of its own (this checkout first on the path)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_the_release_is_the_installed_record_of_the_mapped_library():
    import importlib.metadata

    assert loaded_release(daqp) == importlib.metadata.version("daqp")
    assert loaded_release(daqp) in daqpcall.KNOWN_VERSIONS      # what pyproject pins (0.11.x)


class FakeDist:
    """An installed distribution as importlib.metadata gives it: version, files, locate_file."""

    def __init__(self, version, path: Path, sha256):
        self.version = version
        h = None if sha256 is None else SimpleNamespace(mode="sha256", value=sha256)
        self.files = [SimpleNamespace(hash=h, path=path)]

    def locate_file(self, f):
        return f.path


def test_a_library_that_is_not_the_installed_one_is_refused(tmp_path):
    lib = Path(daqp.__file__).resolve()
    copy = tmp_path / lib.name
    shutil.copyfile(lib, copy)
    with pytest.raises(NotAttached, match="not the daqp library mapped in this process"):
        loaded_release(SimpleNamespace(__file__=str(copy)))          # the same bytes, not the one loaded
    real = daqpcall._digest(lib)
    with pytest.raises(NotAttached, match=r"not the file daqp 0\.11\.0 installed \(its sha256 differs"):
        loaded_release(daqp, [FakeDist("0.11.0", lib, "x" + real[1:])])
    with pytest.raises(NotAttached, match="in no installed daqp distribution's RECORD"):
        loaded_release(daqp, [FakeDist("0.11.0", copy, real)])
    with pytest.raises(NotAttached, match="gives no sha256"):
        loaded_release(daqp, [FakeDist("0.11.0", lib, None)])
    assert loaded_release(daqp, [FakeDist("0.11.9", lib, real)]) == "0.11.9"   # the record decides


FAKE_MODEL = r"""
import ctypes, json
from rtctl.control import daqpcall
from rtctl.control.daqpcall import NotAttached, _Problem, _WorkspaceHead, locate_workspace

# daqp.Model's layout as daqp 0.11 has it: PyObject_HEAD, the workspace pointer, the problem
size = 256
obj = (ctypes.c_char * size)()
base = ctypes.addressof(obj)
want = dict(n=3, m=22, ms=3, f=0x1000, bupper=0x2000, blower=0x3000, sense=0x4000)
_Problem.from_address(base + 24).__init__(3, 22, 3, 0, 0x1000, 0, 0x2000, 0x3000, 0x4000, 0, 0, 0)
slot = ctypes.c_void_p.from_address(base + 16)
elsewhere = _WorkspaceHead(0xdead0, 3, 22, 3)            # readable, but another problem's
good = _WorkspaceHead(base + 24, 3, 22, 3)
out = {}
for name, ptr in [("null", 0), ("misaligned", 0x7f0000001003), ("page zero", 0x10),
                  ("unmapped", 0x7ff0dead0000), ("elsewhere", ctypes.addressof(elsewhere)),
                  ("good", ctypes.addressof(good))]:
    slot.value = ptr
    try:
        out[name] = list(locate_workspace(base, size, want)) == [ptr, base + 24]
    except NotAttached as exc:
        out[name] = str(exc)
print(json.dumps(out))
"""


def test_a_workspace_pointer_that_is_not_valid_is_refused_without_a_crash():
    """A fake daqp.Model whose problem matches but whose workspace pointer is null, misaligned,
    unmapped, or leads to another problem's workspace: each a reason (the old scan read the
    unmapped one directly, which is a segmentation fault), and a valid one is taken."""
    proc = in_a_process(FAKE_MODEL)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out.pop("good") is True
    assert "null or misaligned" in out["null"] and "null or misaligned" in out["misaligned"]
    assert "the workspace at 0x10 is not readable memory" in out["page zero"]
    assert "the workspace at 0x7ff0dead0000 is not readable memory" in out["unmapped"]
    assert "does not lead back to daqp.Model's problem" in out["elsewhere"]


WRONG_SLOT = r"""
import json, math, sys
sys.path.insert(0, "tests")
from rtctl.control import daqpcall
from test_qp import band_run, first_order_qp

daqpcall.WORK_SLOT = int(sys.argv[1])        # look for the workspace pointer in another slot
law = first_order_qp()
ref = first_order_qp(daqp_direct=False)
rl, rr = band_run([law, ref], steps=300)
print(json.dumps({"calls": law.daqp_calls, "reason": law.daqp_calls_reason,
                  "same": all(a[0] == b[0] for a, b in zip(rl, rr)), "active": sum(r[1] for r in rl)}))
"""


@pytest.mark.parametrize("slot, reason", [
    (-3, "workspace"),                  # the object's reference count read as the pointer
    (-2, "does not lead back"),         # its type pointer: readable, but not a workspace
    (1, "null or misaligned"),          # the problem's own ms (3) and padding
    (2, "does not lead back"),          # the problem's H: the Hessian's numbers read as a workspace
    (-40, "outside daqp.Model"),
])
def test_a_real_model_read_with_the_wrong_layout_gives_the_reason_and_the_bindings_calls(slot, reason):
    """daqp.Model's workspace pointer looked for in the wrong slot, as another release's layout
    would place it: the law says why and runs on the binding's calls, with the same commands
    as a law that was built on them; the process exits 0 (no crash)."""
    code = WRONG_SLOT.replace("int(sys.argv[1])", str(slot))
    proc = in_a_process(code)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["calls"] == "binding" and reason in out["reason"], out
    assert out["same"] and out["active"] > 50


def test_the_memory_reader_answers_an_unmapped_address_with_the_reason():
    mem = daqpcall._Memory()
    try:
        x = ctypes.c_double(2.5)
        assert mem.read(ctypes.addressof(x), 8, "a double") == bytes(x)
        with pytest.raises(NotAttached, match="a thing at 0x8 is not readable memory"):
            mem.read(8, 8, "a thing")
    finally:
        mem.close()
