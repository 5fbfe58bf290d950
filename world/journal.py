"""The world's journal: every completed tick, appended to a file as the run goes, so that a run
whose world process is SIGKILLed still has its trajectory (`trailerflock recover DIR`).

File layout (little-endian):

    MAGIC (12 bytes)  header length (uint32)  header (JSON, utf-8)
    record 0, record 1, ...   one fixed-size record per tick, see `record_dtype(n)`

The header holds the run's metadata and the resolved scenario (TOML), so a journal is readable
on its own. A record is (tick, t, wall, state, sigma_before, peer_age, lyapunov, clearance,
power_before, [plant_before], crc): `sigma_before` is the sigma applied over the period that *ends*
at this tick (NaN at tick 0), which is when the world learns it, `power_before` the power P over
that period and `plant_before` (n, 6) the robots' actuator and disturbance rows over it (only in
journals whose header says `"plant": true`, the runs whose plant moves differently from the
model); `wall` is seconds since the journal was opened; `crc` is the CRC-32 of the record's
preceding bytes. Version 1 journals (no power, no plant) are still read, with P unknown (NaN).
A reader keeps the records up to the first torn or corrupt one, so a file cut anywhere reads
as its complete ticks.

Cost on the world's hot path: `follow(log)` only notes how many rows the trajectory log holds;
a background thread packs the new rows and writes them every `flush_interval` seconds (at least
once a second), and `flush()`/`close()` write the rest at every ending. Written data survives the
process's death (it is in the kernel); no fsync, so not a power loss.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..agents.plant import PLANT_DIM, dissipation
from .trajectory import plant_arrays

MAGIC = b"TFJOURNAL\x00\x01\n"
VERSION = 2  # 2: power_before, and plant_before when the header says "plant"
JOURNAL_NAME = "journal.bin"
FLUSH_INTERVAL_S = 0.25
_LEN = struct.Struct("<I")


class JournalError(ValueError):
    """A file that is not a trailerflock journal, or one whose header is unreadable."""


def record_dtype(n: int, plant: bool = False, version: int = VERSION) -> np.dtype:
    """The fixed-size record of one tick of an n-robot run (with the plant rows: `plant`)."""
    fields = [
        ("tick", "<i8"),
        ("t", "<f8"),
        ("wall", "<f8"),
        ("state", "<f8", (n, 7)),
        ("sigma_before", "<f8", (n, 3)),
        ("peer_age", "<i8", (n,)),
        ("lyapunov", "<f8"),
        ("clearance", "<f8", (2,)),
    ]
    if version >= 2:
        fields.append(("power_before", "<f8"))
        if plant:
            fields.append(("plant_before", "<f8", (n, PLANT_DIM)))
    return np.dtype([*fields, ("crc", "<u4"), ("pad", "<u4")])


def _crc_span(dtype: np.dtype) -> int:
    return dtype.fields["crc"][1]


@dataclass(frozen=True)
class JournalHeader:
    """What a journal says about its run: run_id, scenario name, n robots, H, the resolved
    scenario as TOML, when it was opened (unix time), extra metadata, and whether its records
    carry the plant rows (`plant`; `Lockstep.carries_plant`)."""

    run_id: str
    scenario: str
    n: int
    H: float
    scenario_toml: str
    created_unix: float = field(default_factory=time.time)
    extra: dict[str, Any] = field(default_factory=dict)
    plant: bool = False

    def to_bytes(self) -> bytes:
        data = {
            "version": VERSION,
            "run_id": self.run_id,
            "scenario": self.scenario,
            "n": self.n,
            "H": self.H,
            "created_unix": self.created_unix,
            "record_size": record_dtype(self.n, self.plant).itemsize,
            "scenario_toml": self.scenario_toml,
            "extra": self.extra,
            "plant": self.plant,
        }
        body = json.dumps(data).encode()
        return MAGIC + _LEN.pack(len(body)) + body


class Journal:
    """Append-only writer of a run's ticks (see the module docstring)."""

    def __init__(self, path: Path, header: JournalHeader, flush_interval: float = FLUSH_INTERVAL_S):
        if not 0 < flush_interval <= 1.0:
            raise ValueError(f"flush_interval must be in (0, 1] s, got {flush_interval}")
        self.path = Path(path)
        self.header = header
        self.dtype = record_dtype(header.n, header.plant)
        self._crc_at = _crc_span(self.dtype)
        self._t0 = time.monotonic()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self._write(header.to_bytes())
        self._lock = threading.Lock()  # the pending records and the file
        self._pending: list[tuple] = []
        self._log: Any = None
        self._logged = 0  # rows of the followed log that are packed (or queued)
        self._seen = 0  # rows of the followed log known to be complete
        self.written = 0  # records in the file
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(flush_interval,), name="journal", daemon=True
        )
        self._thread.start()

    # -- appending
    def append(
        self,
        tick: int,
        t: float,
        state: np.ndarray,
        sigma_before: np.ndarray | None,
        peer_age: np.ndarray | None,
        lyapunov: float,
        clearance: tuple[float, float],
        power_before: float = math.nan,
        plant_before: np.ndarray | None = None,
    ) -> None:
        """Queue one tick's record (written by the next flush). Ticks must come in order 0, 1,..."""
        wall = time.monotonic() - self._t0
        with self._lock:
            self._pending.append(
                (tick, t, wall, state, sigma_before, peer_age, lyapunov, clearance, power_before,
                 plant_before)
            )  # fmt: skip

    def follow(self, log: Any) -> None:
        """Note that `log` (a world.trajectory.TrajectoryLog, always the same one) has grown: its
        new rows are packed and written by the flusher. O(1), for the world's callback thread."""
        self._log = log
        self._seen = len(log.t)

    def _take_log_rows(self) -> None:
        """(lock held) Queue the followed log's rows that are complete and not yet queued."""
        log, upto = self._log, self._seen
        if log is None:
            return
        wall = time.monotonic() - self._t0
        for j in range(self._logged, upto):
            sigma = log.sigma[j - 1] if j >= 1 else None
            P = log.power[j - 1] if j >= 1 else math.nan
            plant = log.plant[j - 1] if j >= 1 else None
            clear = log.clearance[j]
            self._pending.append(
                (j, log.t[j], wall, log.state[j], sigma, log.peer_age[j], log.lyapunov[j], clear,
                 P, plant)
            )  # fmt: skip
        self._logged = max(self._logged, upto)

    def _pack(self, rows: list[tuple]) -> bytes:
        """Records for `rows`, column by column (a few us a row), each with its CRC."""
        n, m = self.header.n, len(rows)
        tick, t, wall, state, sigma, age, L, clear, P, plant = zip(*rows, strict=True)
        nan = np.full((n, 3), np.nan)
        rec = np.zeros(m, self.dtype)
        rec["tick"], rec["t"], rec["wall"], rec["lyapunov"] = tick, t, wall, L
        rec["state"] = np.asarray(state, dtype=np.float64).reshape(m, n, 7)
        rec["sigma_before"] = np.asarray(
            [nan if s is None else s for s in sigma], dtype=np.float64
        ).reshape(m, n, 3)
        rec["peer_age"] = np.asarray(
            [np.zeros(n, np.int64) if a is None else a for a in age], dtype=np.int64
        ).reshape(m, n)
        rec["clearance"] = np.asarray(clear, dtype=np.float64).reshape(m, 2)
        rec["power_before"] = P
        if self.header.plant:
            none = np.full((n, PLANT_DIM), np.nan)
            rec["plant_before"] = np.asarray(
                [none if r is None else r for r in plant], dtype=np.float64
            ).reshape(m, n, PLANT_DIM)
        raw = bytearray(rec.tobytes())
        size, at = self.dtype.itemsize, self._crc_at
        view = memoryview(raw)
        for k in range(m):
            base = k * size
            _LEN.pack_into(raw, base + at, zlib.crc32(view[base : base + at]))
        view.release()
        return bytes(raw)

    # -- writing
    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]

    def flush(self) -> int:
        """Write every queued record now; the number of records in the file."""
        with self._lock:
            if self._closed:
                return self.written
            self._take_log_rows()
            rows, self._pending = self._pending, []
            if rows:
                self._write(self._pack(rows))
                self.written += len(rows)
            return self.written

    def _run(self, interval: float) -> None:
        while not self._stop.wait(interval):
            try:
                self.flush()
            except OSError:
                return  # disk full or folder gone: the world's own end still writes its files

    def close(self, remove: bool = False) -> None:
        """Flush and close (idempotent); `remove` deletes the file (the run's files are written)."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.flush()
        with self._lock:
            if not self._closed:
                self._closed = True
                os.close(self._fd)
        if remove:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class JournalContents:
    """A journal read back: its header, the arrays of its complete ticks (`arrays()` gives them
    in trajectory.npz form), and how many bytes after them were torn or corrupt."""

    header: JournalHeader
    records: np.ndarray
    torn_bytes: int

    @property
    def ticks(self) -> int:
        """Number of complete records (tick 0 included)."""
        return int(self.records.shape[0])

    def arrays(
        self,
        final_sigma: np.ndarray | None = None,
        delta: tuple[float, float, float] | None = None,
    ) -> dict[str, np.ndarray]:
        """The arrays of trajectory.npz: the last row's sigma (applied after the last tick,
        unknown to the journal) is `final_sigma` or NaN, its power (and plant rows) NaN;
        `dissipation` when the gains `delta` are given; `actuator` and `disturbance` when the
        records carry the plant rows."""
        r = self.records
        K, n = r.shape[0], self.header.n
        sigma = np.full((K, n, 3), np.nan)
        power = np.full(K, np.nan)
        if K > 1:
            sigma[:-1] = r["sigma_before"][1:]
            if "power_before" in r.dtype.names:
                power[:-1] = r["power_before"][1:]
        if final_sigma is not None and K:
            sigma[-1] = final_sigma
        out = {
            "t": r["t"].copy(),
            "state": r["state"].copy(),
            "sigma": sigma,
            "lyapunov": r["lyapunov"].copy(),
            "clearance": r["clearance"].copy(),
            "peer_age": r["peer_age"].copy(),
            "power": power,
        }
        if delta is not None:
            out["dissipation"] = dissipation(out["state"], delta)
        if "plant_before" in r.dtype.names:
            plant = np.full((K, n, PLANT_DIM), np.nan)
            if K > 1:
                plant[:-1] = r["plant_before"][1:]
            out.update(plant_arrays(plant))
        return out


def read_journal(path: Path) -> JournalContents:
    """Read a journal; keep the records up to the first torn, corrupt or out-of-order one."""
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise JournalError(f"{path}: not a trailerflock journal")
    at = len(MAGIC)
    if len(data) < at + _LEN.size:
        raise JournalError(f"{path}: header cut short")
    (size,) = _LEN.unpack_from(data, at)
    at += _LEN.size
    try:
        meta = json.loads(data[at : at + size].decode())
        header = JournalHeader(
            run_id=str(meta["run_id"]),
            scenario=str(meta["scenario"]),
            n=int(meta["n"]),
            H=float(meta["H"]),
            scenario_toml=str(meta["scenario_toml"]),
            created_unix=float(meta["created_unix"]),
            extra=dict(meta.get("extra", {})),
            plant=bool(meta.get("plant", False)),
        )
        version = int(meta["version"])
    except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise JournalError(f"{path}: unreadable header ({exc})") from exc
    if version not in (1, VERSION):
        raise JournalError(f"{path}: journal version {version}, this reader knows 1 and {VERSION}")
    if header.n < 1:
        raise JournalError(f"{path}: header says n = {header.n}")
    at += size
    dtype = record_dtype(header.n, header.plant, version)
    body = memoryview(data)[at:]
    whole = len(body) // dtype.itemsize
    records = np.frombuffer(body[: whole * dtype.itemsize], dtype=dtype)
    crc_at = _crc_span(dtype)
    good = 0
    for k in range(whole):
        base = k * dtype.itemsize
        crc = zlib.crc32(body[base : base + crc_at])
        if crc != int(records["crc"][k]) or int(records["tick"][k]) != k:
            break
        good += 1
    return JournalContents(header, records[:good].copy(), len(body) - good * dtype.itemsize)


def count_records(path: Path) -> int:
    """How many whole records `path` holds now, from its size alone (cheap, for watching a
    run); 0 for a missing or unreadable file. `read_journal` is the one that checks them."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC) + _LEN.size)
            if len(head) < len(MAGIC) + _LEN.size or not head.startswith(MAGIC):
                return 0
            (size,) = _LEN.unpack_from(head, len(MAGIC))
            fh.seek(len(head))
            meta = json.loads(fh.read(size).decode())
            total = os.fstat(fh.fileno()).st_size
    except (OSError, ValueError):
        return 0
    body = total - len(head) - size
    return max(body, 0) // int(meta["record_size"])
