"""Every command line of README.md's code blocks, run for real as a user would run it.

What counts as a command (parsed from README.md itself, so README and code cannot drift):
- the lines inside fenced code blocks (```), joined when a line ends in a backslash;
- that start with `.venv/bin/`, `phtrack `, `configs/` or `python3 ` (a block's other lines, e.g. TOML,
  are not shell);
- a trailing `# comment` (a `#` after whitespace, outside quotes) is not part of the command.

How a block is run (one block = one scenario; the README's lines of a block are its terminals):
- in a fresh copy of the repository (`.venv` linked to the real one), that copy as the current
  directory, so files a command writes (`certs/`, `out/`) and edits land there, not in the repo;
- a line that is one long-running process (`phtrack controller`, `sim`, `bridge`, `record`) is its
  own terminal: started in the background, ready when it listens on the port of its config's
  `[zenoh] listen` (`sim --mavlink tcpin:H:P`: on P; `record`: once it says "recording"); the
  block's next lines run while it runs; at the end of the block each gets Ctrl-C (SIGINT to its
  process group, the last started first) and must exit 0;
- any other line is run to completion by bash with a timeout and must exit 0, except that a
  line ending in `setpoint watch` without `--count` (which runs until Ctrl-C) gets Ctrl-C after
  two frames and must then exit 0;
- `phtrack plot LOG`: the block's `phtrack record LOG` gets Ctrl-C first (README: "after Ctrl-C in
  the recorder's"), and must exit 0;
- a trailing comment `# with [SECTION] KEY = VALUE` (several: separated by `, `; VALUE without a
  comma) on a line that has `--config FILE` is an edit the README asks for: KEY of [SECTION] of
  FILE (in the copy) is set to VALUE before the line runs; the key must exist in the shipped file;
- the first `phtrack setpoint` line of a block starts once the controller hears nav, as a user
  types once the processes are up: the test polls `phtrack setpoint OPTIONS status --json`, with
  that line's --vehicle / --connect / --zenoh-config, until `nav_last_ms` is there (30 s);
- hardware (HARDWARE below): a command naming a real vehicle's MAVLink URL is run against the
  plant's ArduSub face instead, started first as the README says right after that block, with
  the URL rewritten to the face's.

Commands in the prose and tables (inline code spans, `phtrack ...`, joined across line wraps)
are run too when they are complete commands: no `[`, `]`, `|` or `...` and no placeholder (a word
in capitals: OUT, DIR, URL, N). They run two at a time, the longest first, in one copy, as `.venv/bin/phtrack ...`
(the quick start installs it there), and must exit 0 or their code in EXPECTED_EXIT. Spans of a
command that needs the processes of a block (setpoint, controller, sim, bridge, record, plot,
identify, fuzz, view, replay) are the blocks' business and are not run alone.

Not run here: the quick-start lines, which CI runs itself (`.ci/run`; tests/test_readme.py checks
they are README's), and the lines of SKIP with their reason. The README's commands use the
shipped ports (7447-7449, and 5760 for the face); tests run one at a time, so a busy port fails
the test naming it rather than being worked around.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from conftest import ROOT

README = ROOT / "README.md"
COMMAND_START = (".venv/bin/", "phtrack ", "configs/", "python3 ")
LONG_RUNNING = ("controller", "sim", "bridge", "record")
SHIPPED_PORTS = (7447, 7448, 7449)
# The real vehicle's URL -> what runs instead: the README's sentence after the ArduSub block names both.
FACE = ".venv/bin/phtrack sim --config configs/sim.bluerov2_4dof.toml --mavlink tcpin:127.0.0.1:5760"
HARDWARE = {"tcp:192.168.2.2:5760": ("tcp:127.0.0.1:5760", FACE)}
# README lines not run, with the reason (none at present: the inherently long commands, `phtrack demo`,
# `bench soak`, `bench daemon`, `bench ardusub`, appear in README's prose and tables, not in its code blocks).
SKIP: dict[str, str] = {}
# inline spans not run, with the reason
SKIP_INLINE: dict[str, str] = {
    "phtrack demo": "CI runs it (the quick start's `phtrack demo --out out/demo`)",
    "phtrack demo --scenario realistic": "tests/test_demo.py runs it as written (beside the paper's demo, 35 s)",
    "phtrack paper": "tests/test_cli.py runs it as written (in an empty directory) and checks what it writes (10 s)",
    "phtrack bench ardusub": "about three minutes (README); the gotos it measures are run by the ArduSub block here",
    "phtrack bench daemon": "30 s at each of three rates, and README gives no shorter form to check it with",
    "phtrack bench daemon --load 2 --seconds 20": "realtime on and off, 20 s each after start-up (over a minute); "
                                                  "tests/test_load.py runs the same load on the real daemon and plant",
    "phtrack bench soak --minutes 60": "60 minutes, 'not in CI' (README)",
}
EXPECTED_EXIT = {"phtrack paper --rate 300": 1}  # README: "diverges" (exit 1: the check failed)
NEEDS_A_BLOCK = ("setpoint", "controller", "sim", "bridge", "record", "plot", "identify", "fuzz", "view", "replay")
INLINE_TIMEOUT_S = 60.0
LONGEST_FIRST = ("bench", "paper")  # the inline commands' verbs that take longest, in that order
TIMEOUT_S = 90.0  # one foreground line (the gotos with --wait take 5-30 s in real time)
READY_S = 30.0  # a background process up and listening
WATCH_FRAME = re.compile(r"^mode [A-Z]+ \(", re.M)


def ci_lines() -> set[str]:
    """The quick-start lines CI runs itself (.ci/run, the same filter as tests/test_readme.py)."""
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    return {ln for ln in lines if ln and not ln.startswith(("#", "set ", "cd ", "export "))}


def strip_comment(line: str) -> tuple[str, str]:
    """(command, comment): a `#` after whitespace, outside quotes, starts the comment."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1:].strip()
    return line.rstrip(), ""


@dataclass
class Line:
    lineno: int
    command: str
    comment: str


@dataclass
class Block:
    lineno: int  # the opening fence's line in README.md
    lines: list[Line] = field(default_factory=list)


def readme_blocks(text: str) -> list[Block]:
    """The command lines of every fenced code block that has any."""
    blocks, current, pending = [], None, ""
    for i, raw in enumerate(text.splitlines(), 1):
        if raw.lstrip().startswith("```"):
            if current is None:
                current = Block(i)
            else:
                if current.lines:
                    blocks.append(current)
                current = None
            continue
        if current is None:
            continue
        line = pending + raw.strip()
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        if line.startswith(COMMAND_START):
            cmd, comment = strip_comment(line)
            current.lines.append(Line(i, cmd, comment))
    return blocks


def words(command: str) -> list[str]:
    w = shlex.split(command)
    if w and w[0].endswith("/phtrack"):
        w[0] = "phtrack"
    return w


def long_running(command: str) -> bool:
    w = words(command)
    return "&&" not in w and len(w) > 1 and w[0] == "phtrack" and w[1] in LONG_RUNNING


def option(w: list[str], name: str) -> str | None:
    return w[w.index(name) + 1] if name in w else None


def ready_port(work: Path, command: str) -> int | None:
    """The TCP port a long-running command listens on once it is up (None: it listens on none)."""
    w = words(command)
    mav = option(w, "--mavlink")
    if w[1] == "sim" and mav is not None:
        return int(mav.rsplit(":", 1)[1]) if mav.startswith("tcpin:") else None
    if w[1] == "record":
        return None
    default = {"controller": "controller.toml", "sim": "sim.toml", "bridge": "bridge.toml"}[w[1]]
    cfg = option(w, "--config")
    path = work / cfg if cfg else ROOT / "configs" / default  # no --config: the installed package's file
    listen = tomllib.loads(path.read_text())["zenoh"]["listen"]
    return int(listen[0].rsplit(":", 1)[1])


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def edit_config(work: Path, line: Line) -> None:
    """Apply a `# with [SECTION] KEY = VALUE[, [SECTION] KEY = VALUE ...]` comment to the line's --config file."""
    if not line.comment.startswith("with ["):
        return
    edits = re.findall(r"\[([\w.]+)\] (\w+) = ([^,]+)", line.comment)
    assert edits, f"README line {line.lineno}: cannot read the edit {line.comment!r}"
    for section, key, value in edits:
        _set_key(work, line, section, key, value.strip())


def _set_key(work: Path, line: Line, section: str, key: str, value: str) -> None:
    cfg = option(words(line.command), "--config")
    assert cfg is not None, f"README line {line.lineno}: '# with [{section}] {key} = ...' needs --config FILE on the line"
    path = work / cfg
    out, current, done = [], None, False
    for text in path.read_text().splitlines():
        sm = re.match(r"^\[([\w.]+)\]", text)
        if sm:
            current = sm.group(1)
        km = re.match(rf"^{key}\s*=\s*(\S+)(.*)$", text)
        if current == section and km:
            text, done = f"{key} = {value}", True
        out.append(text)
    assert done, f"README line {line.lineno}: {cfg} has no key {key} in [{section}]"
    path.write_text("\n".join(out) + "\n")


class Terminal:
    """One command run by bash in its own process group (a terminal), its output collected."""

    def __init__(self, command: str, cwd: Path, env: dict):
        self.command = command
        self.proc = subprocess.Popen(["bash", "-c", command], cwd=cwd, env=env, start_new_session=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(ln.rstrip() for ln in self.proc.stdout), daemon=True)
        self._reader.start()

    def output(self) -> str:
        return "\n".join(self.lines[-40:])

    def ctrl_c(self, timeout: float = 15.0) -> int | None:
        """SIGINT to the process group, as Ctrl-C in a terminal; the exit code (None: it did not exit)."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def wait_until(self, pred, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return
            if self.proc.poll() is not None:
                self._reader.join(2)
                pytest.fail(f"{self.command!r} exited with {self.proc.returncode} before {what}:\n{self.output()}")
            time.sleep(0.02)
        pytest.fail(f"{self.command!r}: no {what} within {timeout:g} s:\n{self.output()}")


def user_copy(tmp_path: Path) -> Path:
    """The repository as a user's clone: a copy of the working tree, .venv linked to the real one."""
    work = tmp_path / "phtrack"
    shutil.copytree(ROOT, work, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "out", "certs", "__pycache__", ".hypothesis", ".pytest_cache", "*.egg-info", "build"))
    (work / ".venv").symlink_to(ROOT / ".venv")
    return work


def rewrite_hardware(command: str) -> tuple[str, str | None]:
    """(command against the face, the face's command) for a line naming a real vehicle; else (command, None)."""
    for url, (face_url, face) in HARDWARE.items():
        if url in command:
            return command.replace(url, face_url), face
    return command, None


def wait_for_nav(work: Path, env: dict, command: str, others) -> None:
    """Poll the controller's status with the line's connection options until it has had nav."""
    w = words(command.split("&&")[0])
    opts = [x for name in ("--vehicle", "--connect", "--zenoh-config") if name in w for x in (name, option(w, name))]
    probe = [".venv/bin/phtrack", "setpoint", *opts, "status", "--json"]
    deadline, last = time.monotonic() + READY_S, None
    while time.monotonic() < deadline:
        last = subprocess.run(probe, cwd=work, env=env, capture_output=True, text=True, timeout=30)
        if last.returncode == 0 and '"nav_last_ms": null' not in last.stdout and '"nav_last_ms"' in last.stdout:
            return
        time.sleep(0.2)
    pytest.fail(f"{' '.join(probe)}: the controller had no nav within {READY_S:g} s:\n"
                f"{last.stdout if last else ''}{last.stderr if last else ''}{others()}")


def run_block(block: Block, tmp_path: Path) -> list[str]:
    """Run one README block as the docstring says; returns a log of what was done."""
    work = user_copy(tmp_path)
    env = {**os.environ, "MPLBACKEND": "Agg"}
    env.pop("PYTHON", None)
    background: list[Terminal] = []
    foreground: list[Terminal] = []
    log: list[str] = []

    def others() -> str:  # the background terminals' last lines, for a failure message
        return "".join(f"\n--- {b.command}:\n{b.output()}" for b in background)

    def start(command: str) -> Terminal:
        t = Terminal(command, work, env)
        background.append(t)
        port = ready_port(work, command)
        if port is not None:
            t.wait_until(lambda: listening(port), READY_S, f"listener on 127.0.0.1:{port}")
        elif words(command)[1] == "record":
            t.wait_until(lambda: any(ln.startswith("recording ") for ln in t.lines), READY_S, "'recording ...' line")
        return t

    def stop(t: Terminal, why: str) -> None:
        rc = t.ctrl_c()
        assert rc == 0, f"{t.command!r} ({why}): exit {rc} after Ctrl-C, expected 0:\n{t.output()}"
        log.append(f"  Ctrl-C ({why}): exit 0")

    busy = [p for p in (*SHIPPED_PORTS, 5760) if listening(p)]
    if busy:
        pytest.fail(f"README block at line {block.lineno}: port(s) {busy} already in use on 127.0.0.1; the README's "
                    "commands use the shipped ports: stop whatever listens there (another phtrack?) and re-run")
    nav_seen = False
    try:
        for line in block.lines:
            edit_config(work, line)
            command, face = rewrite_hardware(line.command)
            if face is not None:
                log.append(f"line {line.lineno}: the face first: {face}")
                start(face)
            if long_running(command):
                log.append(f"line {line.lineno}: background: {command}")
                start(command)
                continue
            w = words(command)
            if w[:2] == ["phtrack", "plot"]:
                rec = next((t for t in background if words(t.command)[:3] == ["phtrack", "record", w[2]]
                            and t.proc.returncode is None), None)
                assert rec is not None, f"README line {line.lineno}: plot {w[2]} with no recorder of it in the block"
                stop(rec, f"the recorder of {w[2]}, before plot")
            if w[:2] == ["phtrack", "setpoint"] and not nav_seen:
                wait_for_nav(work, env, command, others)
                nav_seen = True
            log.append(f"line {line.lineno}: run: {command}")
            t0 = time.monotonic()
            t = Terminal(command, work, env)
            foreground.append(t)
            segments = command.split("&&")
            last = words(segments[-1])
            if last[:2] == ["phtrack", "setpoint"] and "watch" in last and "--count" not in last:
                t.wait_until(lambda: len(WATCH_FRAME.findall("\n".join(t.lines))) >= 2, TIMEOUT_S, "two watch frames")
                rc = t.ctrl_c()
                assert rc == 0, f"README line {line.lineno}: {command!r}: exit {rc} after Ctrl-C:\n{t.output()}{others()}"
                log.append(f"  two watch frames, Ctrl-C: exit 0 ({time.monotonic() - t0:.1f} s)")
                continue
            try:
                rc = t.proc.wait(TIMEOUT_S)
            except subprocess.TimeoutExpired:
                t.kill()
                pytest.fail(f"README line {line.lineno}: {command!r} did not finish within {TIMEOUT_S:g} s:\n{t.output()}{others()}")
            t._reader.join(2)
            assert rc == 0, f"README line {line.lineno}: {command!r} exited {rc}:\n{t.output()}{others()}"
            log.append(f"  exit 0 ({time.monotonic() - t0:.1f} s)")
        for t in reversed(background):
            if t.proc.returncode is None:
                assert t.proc.poll() is None, f"{t.command!r} exited early with {t.proc.returncode}:\n{t.output()}"
                stop(t, words(t.command)[1])
    finally:
        for t in foreground + background:
            t.kill()
    return log


def readme_inline_commands(text: str) -> list[str]:
    """The complete `phtrack ...` commands of README's inline code spans (outside the fenced blocks)."""
    prose = re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)
    found = []
    for span in re.findall(r"`(phtrack [^`]+)`", prose):
        cmd = " ".join(span.split())
        if re.search(r"[\[\]|]|\.\.\.", cmd) or any(re.fullmatch(r"[A-Z][A-Z0-9_]*", w) for w in cmd.split()):
            continue  # a synopsis, not a command
        if cmd not in found:
            found.append(cmd)
    return found


BLOCKS = readme_blocks(README.read_text())
INLINE = readme_inline_commands(README.read_text())
CI = ci_lines()


def test_readme_commands_are_found_and_accounted_for():
    """The parser sees the README's blocks, and every line is run here, run by CI, or in SKIP."""
    lines = [ln.command for b in BLOCKS for ln in b.lines]
    assert len(BLOCKS) >= 5 and len(lines) >= 15, f"the README parser found only {len(lines)} command lines: {lines}"
    for cmd in CI:
        assert cmd in lines, f"{cmd!r} is run by CI but not a README code block line"
    for cmd in SKIP:
        assert cmd in lines, f"SKIP names {cmd!r}, which is no longer in README"
    for cmd in (*SKIP_INLINE, *EXPECTED_EXIT):
        assert cmd in INLINE, f"SKIP_INLINE or EXPECTED_EXIT names {cmd!r}, which is no longer a README command"
    for url, (face_url, face) in HARDWARE.items():
        text = README.read_text()
        assert url in text and face_url in text and " ".join(face.split()) in " ".join(text.split()), \
            f"README must say how {url} is replaced for a run without the vehicle ({face}, {face_url})"


def _runnable(block: Block) -> bool:
    return any(ln.command not in CI and ln.command not in SKIP for ln in block.lines)


def _block_id(b: Block) -> str:
    w = words(b.lines[0].command)
    return f"line{b.lineno}-" + (w[1] if w[0] == "phtrack" else Path(w[0]).name)


@pytest.mark.parametrize("block", [b for b in BLOCKS if _runnable(b)], ids=_block_id)
def test_readme_block_runs_as_written(block, tmp_path):
    skipped = [ln for ln in block.lines if ln.command in CI or ln.command in SKIP]
    assert not skipped, f"README block at line {block.lineno} mixes skipped and run lines: {skipped}"
    t0 = time.monotonic()
    log = run_block(block, tmp_path)
    print(f"\nREADME block at line {block.lineno} ({time.monotonic() - t0:.1f} s):\n" + "\n".join(log))


def test_readme_inline_commands_run_as_written(tmp_path):
    """The prose's complete `phtrack ...` commands exit 0 (or as EXPECTED_EXIT says)."""
    from concurrent.futures import ThreadPoolExecutor

    work = user_copy(tmp_path)
    env = {**os.environ, "MPLBACKEND": "Agg"}

    def run(cmd: str) -> tuple[str, subprocess.CompletedProcess, float]:
        t0 = time.monotonic()
        r = subprocess.run([".venv/bin/" + cmd.split()[0], *cmd.split()[1:]], cwd=work, env=env, capture_output=True,
                           text=True, timeout=INLINE_TIMEOUT_S)
        return cmd, r, time.monotonic() - t0

    # two at a time (one per core): these are in-process computations with no ports, and none writes where another reads;
    # the long ones first (bench core ~15 s, paper ~10 s, the rest 0.5-3 s), so that the short ones fill in beside them
    todo = sorted((c for c in INLINE if c not in SKIP_INLINE and words(c)[1] not in NEEDS_A_BLOCK),
                  key=lambda c: LONGEST_FIRST.index(words(c)[1]) if words(c)[1] in LONGEST_FIRST else len(LONGEST_FIRST))
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(run, todo))
    ran = []
    for cmd, r, seconds in results:
        expected = EXPECTED_EXIT.get(cmd, 0)
        assert r.returncode == expected, f"README: {cmd!r} exited {r.returncode}, expected {expected}:\n{r.stdout[-2000:]}{r.stderr[-2000:]}"
        ran.append(f"{cmd}: exit {r.returncode} ({seconds:.1f} s)")
    assert len(ran) >= 5, ran
    print("\n" + "\n".join(ran))
