"""Property-based: any mutation of a valid rig config or experiment is either accepted (and
then designs and runs) or rejected with the one-line error; never another exception."""

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.config import ConfigError, load_rig
from rtctl.experiment import load_experiment
from rtctl.plant import plan

ROOT = Path(__file__).resolve().parents[1]
SIM = yaml.safe_load((ROOT / "config" / "sim.yaml").read_text())
EXP = yaml.safe_load((ROOT / "config" / "experiments" / "fig10_alpha21.yaml").read_text())
EXP["rig"] = str(ROOT / "config" / "sim.yaml")


def paths(node, prefix=()):
    """Every key path of a nested mapping/list."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from paths(v, prefix + (i,))


def get(node, path):
    for k in path:
        node = node[k]
    return node


BAD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.just(0), st.just(-1.0), st.just(1e300),
    st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")),
    st.text(max_size=12), st.just("4.4 kgf/cm2"), st.just("5 bar abs"), st.just("-9 kgf/cm2 gauge"),
    st.lists(st.integers(0, 3), max_size=3), st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


@st.composite
def mutated(draw, base):
    data = copy.deepcopy(base)
    all_paths = [p for p in paths(data) if p]
    path = draw(st.sampled_from(all_paths))
    parent, key = get(data, path[:-1]), path[-1]
    op = draw(st.sampled_from(["replace", "delete", "unknown_key", "wrap_list", "scale"]))
    if op == "replace":
        parent[key] = draw(BAD_VALUES)
    elif op == "delete" and isinstance(parent, dict):
        del parent[key]
    elif op == "unknown_key" and isinstance(parent, dict):
        parent[str(key) + draw(st.sampled_from(["_", "x", "s"]))] = parent[key]
    elif op == "wrap_list":
        parent[key] = [parent[key]]
    elif op == "scale" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
        parent[key] = parent[key] * draw(st.sampled_from([-1, 0, 1e-9, 1e9, 0.5, 2]))
    return data


def check_one_line(exc: ConfigError, file: Path):
    text = str(exc)
    assert "\n" not in text and text.startswith(str(file)), text


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=mutated(SIM))
def test_a_mutated_rig_config_is_accepted_or_rejected_in_one_line(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fz") / "rig.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        cfg = load_rig(path)
        designs = plan(cfg)              # accepted: must design too (or say why not, in one line)
        assert all(d.design.Hp >= 1 for d in designs.values())
    except ConfigError as exc:
        check_one_line(exc, path)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=mutated(EXP))
def test_a_mutated_experiment_is_accepted_or_rejected_in_one_line(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fz") / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        exp = load_experiment(path)
        for p in exp.profiles.values():
            assert math.isfinite(p.value(0.5)) or exp.open_loop
    except ConfigError as exc:
        text = str(exc)
        assert "\n" not in text, text


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=mutated(EXP))
def test_as_a_process_a_mutated_experiment_runs_or_exits_2_without_a_traceback(tmp_path_factory, data):
    base = tmp_path_factory.mktemp("fzp")
    path = base / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    out = base / "run"
    proc = subprocess.run([sys.executable, "-m", "rtctl", "run", "--sim", "--fast", "--duration", "0.5",
                           "--experiment", str(path), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    if proc.returncode == 2:
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not (out / "data.tdms").exists()          # nothing half-started
    else:
        assert proc.returncode in (0, 3), proc.stderr[-2000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["final_state"] in ("vented", "fault")


def test_garbage_and_wrong_yaml_files(tmp_path, cli):
    """A file that is not YAML, or YAML that is not a mapping: rtctl check exits 2 with one
    line, no traceback (the first as the process ``python -m rtctl check``, the rest through
    the same main() in this process)."""
    for i, text in enumerate(("{", "a: [1, 2", "\t- x", ":", "kind: rig\nname: [", "\x00\x01", "---\n- 1\n- 2\n",
                              "42", "")):
        path = tmp_path / "bad.yaml"
        path.write_text(text)
        if i == 0:
            proc = subprocess.run([sys.executable, "-m", "rtctl", "check", str(path)], capture_output=True, text=True)
        else:
            proc = cli("check", path)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, (text, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, (text, proc.stderr)
