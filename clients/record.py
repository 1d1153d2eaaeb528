"""`phtrack record OUT.mcap` and `phtrack plot LOG.mcap --out DIR`: a vehicle's bus traffic to an MCAP
file, and the paper's seven figures (and the summary table) from such a file.

The file (clients/recording.py): one JSON channel per bus key with its JSON Schema, the Foxglove
3D channels derived from nav, reference and setpoint, and a `phtrack` metadata record (vehicle,
start time, keys). Chunks are zstd-compressed and closed at least every FLUSH_S, so a recorder
that is killed loses at most that much. Samples arrive on Zenoh's threads and wait in a bounded
queue for the writer; what does not fit is counted as dropped and reported, never silently lost.
"""

from __future__ import annotations

import fnmatch
import json
import math
import collections
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from clients.recording import Channels, RecordingError, read_recording
from plant_sim.closed_loop import Run, columns
from service import bus
from service.config import ZenohConfig
from service.transport import ALL_ENDPOINTS, open_session
from service import validate

FLUSH_S = 1.0  # a chunk is closed at least this often: what a SIGKILL can lose
QUEUE_SAMPLES = 200_000  # ~40 s of a 1 kHz vehicle's traffic waiting for the writer


def record(out: Path, vehicle: str, connect: tuple[str, ...], duration: float | None = None, ready=None,
           listen: tuple[str, ...] = (), zenoh_config: Path | None = None, exclude: tuple[str, ...] = ()) -> int:
    """Record until SIGTERM/SIGINT (or `duration` s); returns the number of samples written.

    `exclude`: globs of keys (relative to phtrack/<vehicle>/, e.g. "truth", "cmd/*") not recorded.

    With `listen`, nodes that connect to the recorder are linked from their start, so
    nothing they publish first is missed (the demo uses this). `zenoh_config`: a Zenoh JSON5
    file used instead of listen/connect (e.g. the observer's TLS config, docs/security.md).
    """
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    keys = bus.Keys(vehicle)
    pending: collections.deque = collections.deque()  # append/popleft are atomic: no lock per sample
    dropped = [0]

    skip = tuple(f"{keys.prefix}/{g}" for g in exclude)

    def on_sample(s) -> None:
        if skip and any(fnmatch.fnmatchcase(str(s.key_expr), g) for g in skip):
            return
        if len(pending) >= QUEUE_SAMPLES:
            dropped[0] += 1
            return
        pending.append((time.time(), str(s.key_expr), s.payload.to_bytes()))

    n = 0
    channels = Channels(vehicle)
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=channels.context,
                                writer_options=MCAPWriteOptions(compression_threads=0))
    session = open_session(ZenohConfig(listen=listen, connect=connect, config_file=zenoh_config))
    # whatever fails from here closes the session (its threads would keep the process
    # alive), and the signal handlers (which would make it ignore SIGTERM) come after the file
    try:
        writer.write_metadata("phtrack", {"vehicle": vehicle, "started": repr(time.time()), "keys": f"{keys.prefix}/**"})
        sub = session.declare_subscriber(f"{keys.prefix}/**", on_sample)  # noqa: F841
        stop, report = threading.Event(), threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        signal.signal(signal.SIGUSR1, lambda *_: report.set())  # "what have you written?" (the demo asks before stopping)
        newest: dict[str, bytes] = {}  # per key, the newest payload written
        print(f"recording {keys.prefix}/** to {out}", flush=True)
        if ready is not None:
            ready()
        deadline = None if duration is None else time.monotonic() + duration
        next_flush = time.monotonic() + FLUSH_S

        def write(item) -> None:
            nonlocal n
            if channels.log(item[1], item[2], item[0]):
                newest[item[1]] = item[2]
                n += 1

        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if report.is_set():
                report.clear()
                print(f"written {json.dumps(written_seqs(newest))}", flush=True)
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + FLUSH_S
            if not pending:
                stop.wait(0.005)  # a batch builds up meanwhile: 5 ms of a 1 kHz vehicle is ~25 samples
            while pending and not report.is_set():
                write(pending.popleft())
        session.close()
        while pending:  # what arrived before the session closed
            write(pending.popleft())
    finally:
        session.close()  # closing twice is harmless
        writer.close()
    print(f"recorded {n} samples, {dropped[0]} dropped (the writer fell behind), {channels.rejected} not phtrack "
          "messages", flush=True)
    return n


def written_seqs(newest: dict[str, bytes]) -> dict[str, int]:
    """Per key, the envelope seq of the newest sample written (keys whose payload has none are left out)."""
    out = {}
    for key, payload in newest.items():
        try:
            out[key] = int(bus.decode_map(payload)["seq"])
        except (ValueError, KeyError, TypeError):
            continue
    return out


def read_log(path: Path, keys: frozenset | None = None):
    """({"vehicle", ...metadata}, [(t, key, message map), ...]) of a recording, in log-time order (the
    bus decoders take the maps as they take payloads); `keys` (relative to phtrack/<vehicle>/, e.g.
    {"nav"}) selects some. ValueError if it is not a recording."""
    def wanted(topic: str) -> bool:
        parts = topic.split("/", 2)
        return parts[0] == bus.PREFIX and len(parts) == 3 and (keys is None or parts[2] in keys)

    try:
        meta, msgs = read_recording(path, topics=wanted)
    except RecordingError as e:
        raise ValueError(f"{e} (recordings before MCAP were msgpack streams: record again)") from None
    header = dict(meta.get("phtrack", {}))
    header["truncated"] = meta["truncated"]
    if "vehicle" not in header:  # a file cut before its metadata record: the vehicle from its keys
        names = {t.split("/")[1] for _, t, _ in msgs}
        if len(names) != 1:
            raise ValueError(f"{path}: no phtrack metadata and {len(names)} vehicles in it")
        header["vehicle"] = names.pop()
    return header, msgs


PLOT_KEYS = frozenset({"nav", "truth", "cmd/wrench", "reference", "status"})


def run_from_log(path: Path) -> tuple[Run, dict]:
    """The tick-by-tick record of a logged run, as the in-process case study makes it.

    One row per `reference` message (the daemon publishes it each tick when
    `[status] publish_reference = true`), joined with the nav sample that tick used
    (by seq) and the wrench it commanded (by nav_seq). Returns (run, last daemon status).
    A 4-DOF vehicle's log (nav of 4-vectors) gives a 4-DOF run (and so the depth figure).
    Where the log holds the plant's truth, the state is the truth published with that nav
    sample (the plant gives it the nav's seq + 1): with nav noise and latency (lockstep:
    truth is the state at the exchange, nav the measurement latency_s before) the errors
    are the vehicle's, not the sensor's.
    """
    header, samples = read_log(path, PLOT_KEYS)
    keys = bus.Keys(header["vehicle"])
    navs, truths, wrench, refs, status = {}, {}, {}, [], {}
    for _, key, payload in samples:
        try:
            if key == keys.nav:
                n = bus.decode_nav(payload)
                navs[n.env.seq] = n
            elif key == keys.truth:
                tr = bus.decode_nav(payload)
                truths[(tr.env.src, tr.env.seq)] = tr
            elif key == keys.cmd_wrench:
                w = bus.decode_wrench(payload)
                wrench.setdefault(w.nav_seq, w)
            elif key == keys.reference:
                refs.append(bus.decode_map(payload))
            elif key == keys.status:
                status = bus.decode_map(payload)
        except bus.BusError:
            continue
    rows = []
    dof = None
    for r in refs:
        n, w = navs.get(r["nav_seq"]), wrench.get(r["nav_seq"])
        if n is None or w is None:
            continue
        n = truths.get((n.env.src, n.env.seq + 1), n)
        k = len(n.eta)
        if dof is None:
            dof = k
        if k != dof or len(r["eta"]) != k or len(r["eta_dot"]) != k or len(w.tau) != k:
            continue  # a tick of another DOF count: not this run's
        rows.append((r["t_tick"], *n.eta, *n.nu, *r["eta"], *r["eta_dot"], *w.tau) + (0.0,) * (len(columns(k)) - 1 - 5 * k))
    if not rows:  # one line naming what is missing and how to get it
        if not samples:
            raise ValueError(f"{path}: no ticks to plot: nothing was recorded for vehicle {header['vehicle']!r} "
                             "(is its controller running? record --vehicle NAME names another)")
        if not refs:
            raise ValueError(f"{path}: no ticks to plot: no {keys.reference} message in {len(samples)} samples; the "
                             "daemon publishes its reference only with [status] publish_reference = true in its config")
        raise ValueError(f"{path}: no ticks to plot: none of the {len(refs)} {keys.reference} messages "
                         "has its nav sample and wrench in the recording")
    data = np.array(rows)
    data[:, 0] -= data[0, 0]
    rate = float(status.get("rate_hz") or 1.0 / np.median(np.diff(data[:, 0])))
    return Run(data, rate, float("nan"), columns(dof)), status


def plot(log: Path, out: Path) -> dict:
    from clients.figures import write_figures
    from service.casestudy import format_table, summarise

    run, status = run_from_log(log)
    summary = summarise(run, t_end=None)
    summary["hdz_final"] = float(status.get("hdz", math.nan))
    summary["plant_rate_hz"] = None
    out.mkdir(parents=True, exist_ok=True)
    write_figures(run, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(format_table(summary))
    return summary


def add_parsers(sub) -> None:
    p = sub.add_parser("record", help="record every phtrack message of a vehicle to an MCAP file")
    p.add_argument("out", type=Path)
    p.add_argument("--vehicle", default="paper_rov")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="also listen here for nodes to connect")
    p.add_argument("--duration", type=validate.arg(validate.duration), default=None,
                   help="seconds (default: until Ctrl-C / SIGTERM)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="a Zenoh JSON5 config to use instead of --connect/--listen (docs/security.md)")
    p.add_argument("--exclude", action="append", default=[], metavar="GLOB",
                   help="keys not to record, relative to phtrack/<vehicle>/ (e.g. truth, 'cmd/*'); repeatable")
    p.set_defaults(func=_record_cmd)
    p = sub.add_parser("plot", help="the paper's seven figures and the summary table from a recording")
    p.add_argument("log", type=Path)
    p.add_argument("--out", type=Path, default=Path("out/plot"))
    p.set_defaults(func=_plot_cmd)


def _record_cmd(args) -> int:
    problem = validate.endpoint_options(args.connect, args.listen)  # before the file is created
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    zc = args.zenoh_config.resolve() if args.zenoh_config is not None else None
    if zc is not None and not zc.is_file():
        print(f"error: --zenoh-config: no such file: {zc}", file=sys.stderr)
        return 2
    try:
        n = record(args.out, args.vehicle, tuple(args.connect or ALL_ENDPOINTS), args.duration,
                   listen=tuple(args.listen), zenoh_config=zc, exclude=tuple(args.exclude))
    except OSError as e:
        print(f"error: {args.out}: cannot write the recording: {e.strerror or e} (give a path in an existing, writable folder)",
              file=sys.stderr)
        return 2
    return 0 if n >= 0 else 1


def _plot_cmd(args) -> int:
    try:
        plot(args.log, args.out)
    except OSError as e:
        print(f"error: {e.filename or args.log}: {e.strerror or e} (give a log `phtrack record` wrote, and an --out "
              "folder that can be written)", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote the figures and summary.json to {args.out}")
    return 0
