"""Fuzzed input: every bad scenario file or --out is one `trailerflock: error:` line, exit 2.

A seeded generator mutates the built-in scenarios, also with a [plant] section (values replaced
by numbers out of range, non-finite or huge ones, strings, lists, tables, deep nesting; keys
deleted or added; per-robot plant entries for unknown or repeated ids; the TOML text truncated,
bytes inserted, binary garbage; robot ids that are no file names; expression strings too long
or nested too deeply). Each case either runs (in-process, t_max of a few ticks, no recording:
exit 0 or 1 with the run's files) or fails with exactly one error line on stderr and exit
status 2. A few cases also run as real subprocesses, to see that no traceback ever reaches the
terminal.
"""

from __future__ import annotations

import contextlib
import io
import random
import subprocess
import tomllib
from importlib import resources
from pathlib import Path

import pytest
import tomli_w
import zenoh
from helpers import CLI

from trailerflock import scenario as S
from trailerflock.experiment import acl, cli
from trailerflock.protocol import keys

QUICK = ["--inprocess", "--no-record", "--quiet"]
SEED = 20240611
N_CASES = 240
T_MAX = 0.3  # three ticks of H = 0.1

NASTY_VALUES = [
    -1,
    0,
    -0.0,
    1e308,
    -1e308,
    1e-308,
    float("inf"),
    float("-inf"),
    float("nan"),
    10**400,
    -(10**30),
    2**64,
    True,
    "",
    "abc",
    "pi/0",
    "9**9**9",
    "(" * 400 + "1" + ")" * 400,
    "1e999",
    "\x00",
    "ü" * 3,
    [],
    [1.0],
    [1.0, 2.0, 3.0, 4.0, 5.0],
    [[[[[]]]]],
    ["a", "b"],
    {},
    {"x": 1.0},
    {"nested": {"deeper": {"deepest": [1, [2, [3]]]}}},
    "A 3/x*",
    "x" * 300,
    "-" * 100_000 + "1",
    "-" * 40 + "1",
]
BAD_IDS = ["A 3/x*", "x" * 300, "y" * 33, "../up", "a.b", "A:1", "Ü", "a\nb", "*", "A1 ", "a/b"]
GOOD_IDS = ["robot_3-b", "z" * 32, "0", "-", "_", "Q7"]
LONG_EXPRESSIONS = [  # (text, whether it is over the length or the nesting limit)
    ("-" * 100_000 + "1", True),  # exhausted the parser's memory before the length limit
    ("-" * 33 + "1", True),  # one operator deeper than allowed
    ("-" * 32 + "1", False),  # as deep as allowed: 1.0
    ("(" * 150 + "1" + ")" * 150, True),
    ("+1" * 150, True),
    ("1." + "0" * 198, False),  # as long as allowed: 1.0
    ("pi/" + "1" * 300, True),
]
N_TARGETED = 40


def _builtin_text(name: str) -> str:
    return (resources.files("trailerflock.scenario.builtins") / f"{name}.toml").read_text()


def _short_run(name: str) -> dict:
    data = tomllib.loads(_builtin_text(name))
    data["run"]["t_max"] = T_MAX
    return data


def _paths(node, prefix=()):
    """Every key path into a parsed TOML document (tables and arrays of tables)."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, dict | list):
                yield (*prefix, i)
                yield from _paths(v, (*prefix, i))


def _parent(data, path):
    node = data
    for k in path[:-1]:
        node = node[k]
    return node


def _deep(depth: int):
    value = 1.0
    for _ in range(depth):
        value = [value]
    return value


def _mutate_data(rng: random.Random, data: dict, under: str | None = None) -> tuple[str, bytes]:
    """One structural mutation of a parsed scenario (with `under`, inside that top-level
    table); (description, TOML bytes)."""
    paths = [p for p in _paths(data) if p[-1] != "t_max" and under in (None, p[0])]
    path = rng.choice(paths)
    parent = _parent(data, path)
    kind = rng.choice(("value", "value", "value", "delete", "add", "deep"))
    where = ".".join(map(str, path))
    if kind == "value":
        value = rng.choice(NASTY_VALUES)
        parent[path[-1]] = value
        what = f"{where} = {value!r:.40}"
    elif kind == "delete":
        if isinstance(parent, list):
            parent.pop(path[-1])
        else:
            del parent[path[-1]]
        what = f"delete {where}"
    elif kind == "add":
        target = parent[path[-1]] if isinstance(parent[path[-1]], dict) else data
        target[rng.choice(("extra", "X", "v_max2", "omega"))] = rng.choice(NASTY_VALUES[:12])
        what = f"add a key near {where}"
    else:
        parent[path[-1]] = _deep(rng.choice((50, 200)))
        what = f"{where} nested deeply"
    return what, tomli_w.dumps(data).encode()


def _mutate_text(rng: random.Random, text: str) -> tuple[str, bytes]:
    """One mutation of the TOML text itself; (description, file bytes)."""
    raw = text.encode()
    kind = rng.choice(("truncate", "insert", "line", "binary", "deep", "bigint"))
    k = rng.randrange(len(raw))
    if kind == "truncate":
        return f"truncated at byte {k}", raw[:k]
    if kind == "insert":
        junk = bytes(
            rng.choice((b"\xff", b"\xc3", b"\x00", b"[", b"=", b'"', b"\n[[", b"\xfe\xff"))
        )
        return f"bytes {junk!r} at {k}", raw[:k] + junk + raw[k:]
    if kind == "line":
        lines = text.splitlines()
        i = rng.randrange(len(lines))
        lines[i] = rng.choice(("x = ", "[robots", "= 1", "name = 'dup'", lines[i] + lines[i]))
        return f"line {i + 1} garbled", "\n".join(lines).encode()
    if kind == "binary":
        return "binary file", bytes(rng.randrange(256) for _ in range(rng.randrange(1, 2000)))
    if kind == "deep":
        d = rng.choice((1000, 5000))
        return f"array nested {d} deep", text.encode() + b"\nextra = " + b"[" * d + b"]" * d
    return "an integer of 5000 digits", text.replace("dt = 0.02", "dt = 1" + "0" * 5000).encode()


def _mutate_targeted(rng: random.Random, data: dict) -> tuple[str, bytes]:
    """A robot id (bad, or unusual but valid), or a number as a long or deeply nested expression;
    the description ends with `(refused)` where the case must be refused."""
    if rng.random() < 0.5:
        k = rng.randrange(len(data["robots"]))
        rid = rng.choice(BAD_IDS + GOOD_IDS)
        data["robots"][k]["id"] = rid
        verdict = "refused" if rid in BAD_IDS else "valid"
        return f"robots[{k}].id = {rid!r:.40} ({verdict})", tomli_w.dumps(data).encode()
    numbers = [p for p in _paths(data) if isinstance(_parent(data, p)[p[-1]], float)]
    path = rng.choice([p for p in numbers if p[-1] != "t_max"])
    text, over = rng.choice(LONG_EXPRESSIONS)
    _parent(data, path)[path[-1]] = text
    verdict = "refused" if over else "within the limits"
    where = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path).lstrip(".")
    what = f"{where} = an expression of {len(text)} characters ({verdict})"
    return what, tomli_w.dumps(data).encode()


def cases() -> list[tuple[str, bytes]]:
    rng = random.Random(SEED)
    out = []
    for k in range(N_CASES):
        name = ("line", "arrowhead", "column")[k % 3]
        if rng.random() < 0.7:
            what, content = _mutate_data(rng, _short_run(name))
        else:
            text = tomli_w.dumps(_short_run(name))
            what, content = _mutate_text(rng, text)
        out.append((f"{k:03d} {name}: {what}", content))
    for k in range(N_CASES, N_CASES + N_TARGETED):
        name = ("line", "arrowhead", "column")[k % 3]
        what, content = _mutate_targeted(rng, _short_run(name))
        out.append((f"{k:03d} {name}: {what}", content))
    return out


CASES = cases()

N_PLANT = 60
PLANT_IDS = ["B9", "", 3, "A 3/x*", None]  # a robot not in the scenario, bad ids, no id


def _with_plant(data: dict) -> dict:
    """The scenario with a [plant] section that sets every key, an override and alternation."""
    second = data["robots"][1]["id"]
    data["plant"] = {
        "seed": 3,
        "disturbance_std": [0.02, 0.01, 0.01],
        "disturbance_bias": 0.001,
        "correlation_time": 0.5,
        "lag": 0.1,
        "gain_error": 0.02,
        "saturation": [2.0, 1.0, 1.0],
        "L1_error": 0.01,
        "L2_error": -0.01,
        "pose_noise": [0.01, 0.01, 0.002, 0.002],
        "alternate": ["gain_error", "L1_error"],
        "robots": [{"id": second, "L2_error": 0.02, "lag": 0.2, "gain_error": [0.1, 0.0, -0.1]}],
    }
    return data


def plant_cases() -> list[tuple[str, bytes]]:
    """Mutations inside the [plant] section: values, deleted and added keys, deep nesting, and
    per-robot entries for robots that are not in the scenario or twice."""
    rng = random.Random(SEED + 16)
    out = []
    for k in range(N_PLANT):
        name = ("line", "arrowhead", "column")[k % 3]
        data = _with_plant(_short_run(name))
        if k % 5 == 4:
            rid = rng.choice(PLANT_IDS + ["dup"])
            entries = data["plant"]["robots"]
            if rid == "dup":
                entries.append(dict(entries[0]))
            elif rid is None:
                del entries[0]["id"]
            else:
                entries[0]["id"] = rid
            what, content = f"plant.robots[0].id = {rid!r} (refused)", tomli_w.dumps(data).encode()
        else:
            what, content = _mutate_data(rng, data, under="plant")
        out.append((f"{k:03d} {name} with a plant: {what}", content))
    return out


PLANT_CASES = plant_cases()


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    return rc, out.getvalue(), err.getvalue()


def check_one_line(rc: int, err: str) -> str:
    lines = err.splitlines()
    assert rc == 2, f"exit {rc}, stderr {err!r}"
    assert len(lines) == 1, f"expected one line, got {err!r}"
    assert lines[0].startswith("trailerflock: error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


def test_enough_distinct_cases():
    assert len(CASES) >= 200
    assert len({content for _, content in CASES}) >= 200
    assert len({content for _, content in PLANT_CASES}) >= N_PLANT - 5


@pytest.mark.parametrize("what,content", PLANT_CASES, ids=[c[0][:60] for c in PLANT_CASES])
def test_mutated_plant_section_runs_or_fails_with_one_line(what, content, tmp_path):
    """The [plant] cases as the others: a run, or one line naming the file; a bad per-robot
    id is refused naming 'plant.robots[k].id'."""
    path = tmp_path / "scenario.toml"
    path.write_bytes(content)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(["run", str(path), *QUICK, "--out", str(out)])
    if rc in (0, 1):
        assert not what.endswith("(refused)"), what
        assert (out / "summary.json").is_file() and "wrote" in stdout, what
        assert S.load(out / "scenario.toml").plant == S.load(path).plant, what
        return
    line = check_one_line(rc, err)
    assert str(path) in line, f"{what}: the file is not named: {line}"
    if what.endswith("(refused)"):
        assert "'plant.robots[" in line and ".id'" in line, (what, line)


def test_the_plant_generator_finds_both_kinds():
    ran = refused = 0
    for _, content in PLANT_CASES:
        try:
            S.loads(content.decode())
            ran += 1
        except S.ScenarioError:
            refused += 1
    assert ran >= 5 and refused >= 20, (ran, refused)


def test_a_wrong_type_at_every_plant_key_names_that_key(tmp_path):
    base = _with_plant(tomllib.loads(_builtin_text("line")))
    leaves = [leaf[0] for leaf in _leaves(base) if leaf[0].startswith("plant.")]
    leaves = sorted({w.split("[")[0] if w.startswith("plant.alternate") else w for w in leaves})
    assert len(leaves) >= 20, leaves
    for k, where in enumerate(leaves):
        mutated = _with_plant(tomllib.loads(_builtin_text("line")))
        node, parts = mutated, where.replace("]", "").replace("[", ".").split(".")
        for part in parts[:-1]:
            node = node[int(part)] if part.isdigit() else node[part]
        last = int(parts[-1]) if parts[-1].isdigit() else parts[-1]
        node[last] = {"wrong": 1}
        path = tmp_path / f"{k}.toml"
        path.write_text(tomli_w.dumps(mutated))
        rc, _, err = run_cli(["run", str(path), *QUICK])
        line = check_one_line(rc, err)
        assert f"'{where}'" in line, (where, line)


@pytest.mark.parametrize("what,content", CASES, ids=[c[0][:60] for c in CASES])
def test_mutated_scenario_runs_or_fails_with_one_line(what, content, tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_bytes(content)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(
        ["run", str(path), "--inprocess", "--no-record", "--quiet", "--out", str(out)]
    )
    if rc in (0, 1):
        assert (out / "summary.json").is_file(), f"{what}: exit {rc} but no summary"
        assert (out / "trajectory.npz").is_file()
        assert "wrote" in stdout
        _check_names_from_ids(out, tmp_path / "logs")
        return
    line = check_one_line(rc, err)
    assert str(path) in line or "scenario" in line, f"{what}: the file is not named: {line}"


def _check_names_from_ids(out: Path, logs: Path) -> None:
    """Every id of an accepted scenario makes the names a distributed run makes of it: the log
    logs/agent-<ID>.log and the ACL file client-agent-<ID>.json5 (files right inside logs/),
    and one segment of a Zenoh key."""
    logs.mkdir()
    for rid in S.load(out / "scenario.toml").ids:
        for name in (f"agent-{rid}.log", acl.client_file(acl.agent_user(rid))):
            path = logs / name
            path.touch()
            assert path.parent == logs and path.is_file(), rid
        key = str(zenoh.KeyExpr(f"{keys.ROOT}/{rid}/state"))
        assert key.split("/")[1] == rid and not set(rid) & set("*$?#"), rid


def test_targeted_cases_refuse_bad_ids_and_long_expressions(tmp_path):
    """The id and expression cases: a bad id, or an expression over a limit, is one line naming
    the field; a valid unusual id runs."""
    refused = ran = 0
    for k, (what, content) in enumerate(CASES[N_CASES:]):
        path = tmp_path / f"{k}.toml"
        path.write_bytes(content)
        rc, _, err = run_cli(["run", str(path), *QUICK, "--out", str(tmp_path / f"o{k}")])
        if what.endswith("(refused)"):
            line = check_one_line(rc, err)
            field = what.split(": ", 1)[1].split(" = ")[0]
            assert f"'{field}'" in line, (what, line)
            refused += 1
        elif what.endswith("(valid)"):
            assert rc in (0, 1), (what, err)
            ran += 1
    assert refused >= 10 and ran >= 3, (refused, ran)


def test_the_generator_finds_both_kinds(tmp_path):
    """The cases are not all refused (some mutations stay valid) nor all accepted."""
    ran = refused = 0
    for k, (_, content) in enumerate(CASES[:60]):
        path = tmp_path / f"{k}.toml"
        path.write_bytes(content)
        rc, _, _ = run_cli(
            [
                "run",
                str(path),
                "--inprocess",
                "--no-record",
                "--quiet",
                "--out",
                str(tmp_path / f"o{k}"),
            ]
        )
        ran += rc in (0, 1)
        refused += rc == 2
    assert ran >= 3 and refused >= 30, (ran, refused)


@pytest.mark.parametrize(
    "value,field",
    [
        ("1e308", "robot.L1"),
        ("inf", "target.x"),
        ("nan", "gains.alpha"),
        ("1" + "0" * 400, "limits.v_max"),
        ('"9**9**9"', "run.dt"),
        ("[1.0, 2.0]", "obstacles[0].radius"),
        ("-3", "comm.seed"),
        ('"abc"', "robots[1].start.v"),
        ("{ a = 1 }", "gains.beta"),
        ('"A 3/x*"', "robots[2].id"),
        ('"' + "x" * 300 + '"', "robots[0].id"),
        ('"' + "-" * 100_000 + '1"', "robots[1].start.v"),
        ('"' + "-" * 33 + '1"', "target.theta1"),
        ('"' + "(" * 150 + "1" + ")" * 150 + '"', "obstacles[1].x"),
    ],
)
def test_bad_value_names_the_field(value, field, tmp_path):
    text = _builtin_text("line")
    section, key = field.rsplit(".", 1)
    data = tomllib.loads(text)
    parent = data
    for part in section.replace("]", "").replace("[", ".").split("."):
        parent = parent[int(part)] if part.isdigit() else parent[part]
    parent[key] = "@@@"
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data).replace('"@@@"', value))
    rc, _, err = run_cli(["run", str(path), "--inprocess", "--no-record", "--out", str(tmp_path)])
    line = check_one_line(rc, err)
    assert f"'{field}'" in line, line


def _subprocess(args: list[str], cwd: Path) -> tuple[int, str]:
    proc = subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        timeout=120,
        cwd=cwd,
    )
    return proc.returncode, proc.stderr


def _edge_cases(tmp_path: Path) -> list[tuple[list[str], str]]:
    """(arguments after `run`, text the error line must hold) for files and folders."""
    latin = tmp_path / "latin1.toml"
    latin.write_bytes(_builtin_text("line").replace("Figure 6", "Figur\xe9 6").encode("latin-1"))
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    truncated = tmp_path / "truncated.toml"
    truncated.write_text(_builtin_text("line")[:1500])
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    return [
        ([str(latin)], "not UTF-8"),
        ([str(binary)], "binary.toml"),
        (["line", "--out", str(a_file)], "is a file"),
        (["line", "--out", "/sys/fs/trailerflock-test-out"], "cannot create"),
        ([str(truncated)], "not valid TOML"),
        (["line", "--out", str(a_file / "sub")], "cannot create"),
        (["line", "--agent-timeout", "-1"], "agent_timeout"),
        (["line", "--realtime", "0"], "realtime"),
        (["line", "--delay", "inf"], "'comm.delay'"),
        (["line", "--t-max", "1e400"], "'run.t_max'"),
        ([str(tmp_path)], "is a folder"),
    ]


def test_files_and_folders_fail_with_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args, needle in _edge_cases(tmp_path):
        rc, _, err = run_cli(["run", *args, "--inprocess", "--no-record", "--quiet"])
        line = check_one_line(rc, err)
        assert needle in line, (args, line)
    assert not (tmp_path / "runs").exists(), "a refused run left a folder behind"


def test_real_processes_never_print_a_traceback(tmp_path):
    for args, needle in _edge_cases(tmp_path)[:4]:
        rc, err = _subprocess(["run", *args, "--inprocess", "--no-record", "--quiet"], tmp_path)
        line = check_one_line(rc, err)
        assert needle in line, (args, line)
    assert not (tmp_path / "runs").exists(), "a refused run left a folder behind"


def _leaves(node, path=""):
    """(path as the error messages write it, parent, key) of every leaf value."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        where = f"{path}[{k}]" if isinstance(node, list) else (f"{path}.{k}" if path else k)
        if isinstance(v, dict | list) and v and not (isinstance(v, list) and k == "gamma"):
            yield from _leaves(v, where)
        else:
            yield where, node, k


def test_a_wrong_type_at_every_key_names_that_key(tmp_path):
    data = tomllib.loads(_builtin_text("line"))
    leaves = list(_leaves(data))
    assert len(leaves) > 80
    for k, (where, _, _) in enumerate(leaves):
        mutated = tomllib.loads(_builtin_text("line"))
        _, parent, key = next(leaf for leaf in _leaves(mutated) if leaf[0] == where)
        parent[key] = {"wrong": 1} if not isinstance(parent[key], dict) else "wrong"
        path = tmp_path / f"{k}.toml"
        path.write_text(tomli_w.dumps(mutated))
        rc, _, err = run_cli(["run", str(path), "--inprocess", "--no-record", "--quiet"])
        line = check_one_line(rc, err)
        assert f"'{where}'" in line, (where, line)
