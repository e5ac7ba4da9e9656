"""The results store: one SQLite file (WAL) with runs, sections, defects, artefacts and the safety latch.

Every write is its own committed transaction, so a section is on disk before the next move starts and a
crash of the station (even ``kill -9``) loses nothing that was measured. A run left in state ``running`` by
a process that no longer exists is marked ``interrupted`` the next time the store is opened; it can be
resumed from its next unfinished section.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import socket
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from station.errors import InputError
from station.plain import to_plain

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    recipe_name TEXT NOT NULL,
    recipe_sha256 TEXT NOT NULL,
    recipe_text TEXT NOT NULL,
    recipe_source TEXT,
    part_id TEXT NOT NULL,
    config_json TEXT NOT NULL,
    calibration_json TEXT NOT NULL,
    versions_json TEXT NOT NULL,
    estimate_json TEXT NOT NULL DEFAULT '{}',
    started_at TEXT NOT NULL,
    ended_at TEXT,
    state TEXT NOT NULL,
    verdict TEXT,
    cause_json TEXT,
    timing_json TEXT NOT NULL DEFAULT '{}',
    resumed_from INTEGER REFERENCES runs(id),
    recording_dir TEXT,
    pid INTEGER,
    host TEXT,
    sections_planned INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS sections (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    section_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    seam_id TEXT NOT NULL,
    idx INTEGER NOT NULL,
    s_mm REAL NOT NULL,
    bead_expected INTEGER NOT NULL,
    status TEXT NOT NULL,
    verdict TEXT,
    width_mm REAL,
    height_mm REAL,
    area_mm2 REAL,
    offset_mm REAL,
    confidence REAL,
    failures_json TEXT NOT NULL DEFAULT '[]',
    flags_json TEXT NOT NULL DEFAULT '[]',
    data_json TEXT NOT NULL DEFAULT '{}',
    trigger_id INTEGER,
    t_exposure_s REAL,
    copied_from INTEGER,
    updated_at TEXT NOT NULL,
    PRIMARY KEY (run_id, section_id)
);
CREATE TABLE IF NOT EXISTS defects (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    seam_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    s_start_mm REAL NOT NULL,
    s_end_mm REAL NOT NULL,
    sections_json TEXT NOT NULL,
    detail_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS artefacts (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    section_id TEXT,
    kind TEXT NOT NULL,
    mime TEXT NOT NULL,
    data BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS safety_latch (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    set_at TEXT NOT NULL,
    run_id INTEGER,
    cause_json TEXT NOT NULL,
    acknowledged_at TEXT,
    ack_note TEXT
);
CREATE INDEX IF NOT EXISTS sections_by_run ON sections(run_id, seq);
"""

SECTION_DONE = ("measured", "no_bead", "not_measured")


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def dumps(value: Any) -> str:
    return json.dumps(to_plain(value, nonfinite_to_none=True), allow_nan=False)


@dataclass(frozen=True)
class RunRow:
    id: int
    recipe_name: str
    recipe_sha256: str
    part_id: str
    state: str
    verdict: str | None
    started_at: str
    ended_at: str | None
    resumed_from: int | None
    sections_planned: int
    cause: dict[str, Any] | None
    recording_dir: str | None


class Store:
    """Thread-safe: the engine thread and the measurement worker share one connection behind a lock."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=10.0, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise InputError(f"{self.path}: not a usable results database ({exc})") from exc
        self._lock = threading.Lock()
        self.mark_interrupted_runs()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _query(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._db.execute(sql, args).fetchall())

    # ---------------------------------------------------------------------------------------------- runs

    def create_run(
        self,
        *,
        recipe_name: str,
        recipe_sha256: str,
        recipe_text: str,
        recipe_source: str,
        part_id: str,
        config: dict[str, Any],
        calibration: dict[str, Any],
        versions: dict[str, Any],
        estimate: dict[str, Any],
        sections_planned: int,
        resumed_from: int | None = None,
        recording_dir: str | None = None,
    ) -> int:
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO runs (recipe_name, recipe_sha256, recipe_text, recipe_source, part_id,"
                " config_json, calibration_json, versions_json, estimate_json, started_at, state,"
                " resumed_from, recording_dir, pid, host, sections_planned)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?, ?)",
                (
                    recipe_name,
                    recipe_sha256,
                    recipe_text,
                    recipe_source,
                    part_id,
                    dumps(config),
                    dumps(calibration),
                    dumps(versions),
                    dumps(estimate),
                    now_iso(),
                    resumed_from,
                    recording_dir,
                    os.getpid(),
                    socket.gethostname(),
                    sections_planned,
                ),
            )
            run_id = cur.lastrowid
        assert run_id is not None
        return int(run_id)

    def finish_run(
        self,
        run_id: int,
        *,
        state: str,
        verdict: str | None,
        cause: dict[str, Any] | None,
        timing: dict[str, Any],
    ) -> None:
        with self._tx() as db:
            db.execute(
                "UPDATE runs SET state = ?, verdict = ?, cause_json = ?, timing_json = ?, ended_at = ?"
                " WHERE id = ?",
                (state, verdict, None if cause is None else dumps(cause), dumps(timing), now_iso(), run_id),
            )

    def mark_interrupted_runs(self) -> list[int]:
        """Runs still 'running' whose process is gone (on this host) are marked 'interrupted'."""
        host = socket.gethostname()
        stale = []
        for row in self._query("SELECT id, pid, host FROM runs WHERE state = 'running'"):
            if row["host"] == host and row["pid"] is not None and not _pid_alive(int(row["pid"])):
                stale.append(int(row["id"]))
        for run_id in stale:
            with self._tx() as db:
                db.execute(
                    "UPDATE runs SET state = 'interrupted', ended_at = ?, cause_json = ? WHERE id = ?",
                    (
                        now_iso(),
                        dumps({"code": "INTERRUPTED", "message": "the station process ended mid-run"}),
                        run_id,
                    ),
                )
        return stale

    def run(self, run_id: int) -> RunRow:
        rows = self._query("SELECT * FROM runs WHERE id = ?", (run_id,))
        if not rows:
            raise InputError(f"no run {run_id} in {self.path}", detail={"run": run_id})
        return _run_row(rows[0])

    def run_doc(self, run_id: int) -> dict[str, Any]:
        """Everything stored about a run, JSON-ready (for the report and exports)."""
        rows = self._query("SELECT * FROM runs WHERE id = ?", (run_id,))
        if not rows:
            raise InputError(f"no run {run_id} in {self.path}", detail={"run": run_id})
        r = rows[0]
        doc = {k: r[k] for k in r.keys() if not k.endswith("_json")}  # noqa: SIM118
        for k in ("config", "calibration", "versions", "estimate", "cause", "timing"):
            raw = r[f"{k}_json"]
            doc[k] = None if raw is None else json.loads(raw)
        return doc

    def runs(self, limit: int = 50) -> list[RunRow]:
        return [_run_row(r) for r in self._query("SELECT * FROM runs ORDER BY id DESC LIMIT ?", (limit,))]

    # ------------------------------------------------------------------------------------------ sections

    def put_section(self, run_id: int, row: dict[str, Any]) -> None:
        """Insert or replace one section row (a capture, then its measurement); committed on return."""
        cols = [
            "section_id",
            "seq",
            "seam_id",
            "idx",
            "s_mm",
            "bead_expected",
            "status",
            "verdict",
            "width_mm",
            "height_mm",
            "area_mm2",
            "offset_mm",
            "confidence",
            "trigger_id",
            "t_exposure_s",
            "copied_from",
        ]
        values = [to_plain(row.get(c), nonfinite_to_none=True) for c in cols]
        values[cols.index("bead_expected")] = int(bool(row.get("bead_expected", True)))
        json_cols = {"failures_json": row.get("failures", []), "flags_json": row.get("flags", [])}
        json_cols["data_json"] = row.get("data", {})
        with self._tx() as db:
            db.execute(
                f"INSERT OR REPLACE INTO sections (run_id, {', '.join(cols)}, {', '.join(json_cols)},"
                f" updated_at) VALUES ({', '.join('?' * (len(cols) + len(json_cols) + 2))})",
                (run_id, *values, *(dumps(v) for v in json_cols.values()), now_iso()),
            )

    def sections(self, run_id: int) -> list[dict[str, Any]]:
        out = []
        for r in self._query("SELECT * FROM sections WHERE run_id = ? ORDER BY seq", (run_id,)):
            d = {k: r[k] for k in r.keys() if not k.endswith("_json")}  # noqa: SIM118
            d["bead_expected"] = bool(d["bead_expected"])
            d["failures"] = json.loads(r["failures_json"])
            d["flags"] = json.loads(r["flags_json"])
            d["data"] = json.loads(r["data_json"])
            out.append(d)
        return out

    # ------------------------------------------------------------------------------- defects, artefacts

    def replace_defects(self, run_id: int, defects: list[dict[str, Any]]) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM defects WHERE run_id = ?", (run_id,))
            for d in defects:
                db.execute(
                    "INSERT INTO defects (run_id, seam_id, kind, s_start_mm, s_end_mm, sections_json,"
                    " detail_json) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (
                        run_id,
                        d["seam_id"],
                        d["kind"],
                        float(d["s_start_mm"]),
                        float(d["s_end_mm"]),
                        dumps(d["sections"]),
                        dumps(d.get("detail", {})),
                    ),
                )

    def defects(self, run_id: int) -> list[dict[str, Any]]:
        out = []
        for r in self._query("SELECT * FROM defects WHERE run_id = ? ORDER BY id", (run_id,)):
            out.append(
                {
                    "seam_id": r["seam_id"],
                    "kind": r["kind"],
                    "s_start_mm": r["s_start_mm"],
                    "s_end_mm": r["s_end_mm"],
                    "sections": json.loads(r["sections_json"]),
                    "detail": json.loads(r["detail_json"]),
                }
            )
        return out

    def put_artefact(self, run_id: int, section_id: str | None, kind: str, mime: str, data: bytes) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO artefacts (run_id, section_id, kind, mime, data) VALUES (?, ?, ?, ?, ?)",
                (run_id, section_id, kind, mime, sqlite3.Binary(data)),
            )

    def artefacts(self, run_id: int, kind: str | None = None) -> list[dict[str, Any]]:
        sql = "SELECT section_id, kind, mime, data FROM artefacts WHERE run_id = ?"
        args: tuple[Any, ...] = (run_id,)
        if kind is not None:
            sql += " AND kind = ?"
            args = (run_id, kind)
        return [dict(r) for r in self._query(sql, args)]

    # -------------------------------------------------------------------------------------- safety latch

    def latch(self, cause: dict[str, Any], run_id: int | None = None) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO safety_latch (set_at, run_id, cause_json) VALUES (?, ?, ?)",
                (now_iso(), run_id, dumps(cause)),
            )

    def active_latch(self) -> dict[str, Any] | None:
        rows = self._query("SELECT * FROM safety_latch WHERE acknowledged_at IS NULL ORDER BY id LIMIT 1")
        if not rows:
            return None
        return {"set_at": rows[0]["set_at"], "run_id": rows[0]["run_id"], **json.loads(rows[0]["cause_json"])}

    def acknowledge(self, note: str = "") -> int:
        with self._tx() as db:
            cur = db.execute(
                "UPDATE safety_latch SET acknowledged_at = ?, ack_note = ? WHERE acknowledged_at IS NULL",
                (now_iso(), note),
            )
            return int(cur.rowcount)


def _run_row(r: sqlite3.Row) -> RunRow:
    return RunRow(
        id=int(r["id"]),
        recipe_name=r["recipe_name"],
        recipe_sha256=r["recipe_sha256"],
        part_id=r["part_id"],
        state=r["state"],
        verdict=r["verdict"],
        started_at=r["started_at"],
        ended_at=r["ended_at"],
        resumed_from=r["resumed_from"],
        sections_planned=int(r["sections_planned"]),
        cause=None if r["cause_json"] is None else json.loads(r["cause_json"]),
        recording_dir=r["recording_dir"],
    )


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie child still answers kill(0); treat it as gone.
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True
