"""`phtrack fleet-config DESC.toml --out DIR`: every config of a fleet from its description (issue 16).

The shell of service/fleet_config.py: it reads the description and the base configs it names,
refuses a bad one (exit 2, naming the file and the key) before writing anything, then makes the
CA (kept when DIR already has one, as configs/security/make_certs.sh), one key and certificate
per identity with the `openssl` command, and writes the Zenoh JSON5, daemon and plant TOML files
and DIR/COMMANDS.md (docs/fleet.md). Private keys are mode 0600.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from service.config import ConfigError
from service.fleet_config import Fleet, Identity, identities, load_fleet, render

DAYS = 365  # leaf certificates' validity; the CA's is 5 times this (as make_certs.sh)
ROLES = ("controller", "sim")  # whose base config `--set` edits


def parse_sets(items: list[str]) -> dict[str, dict[str, str]]:
    """`--set ROLE.SECTION.KEY=VALUE` options as {role: {"section.key": "toml value"}}; ValueError naming a bad one."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, eq, value = item.partition("=")
        role, _, rest = key.partition(".")
        if not eq or role not in ROLES or "." not in rest or not value:
            raise ValueError(f"--set {item!r}: expected ROLE.SECTION.KEY=VALUE with ROLE one of {', '.join(ROLES)} and "
                             "VALUE a TOML value, e.g. controller.watchdog.nav_timeout_s=0.1")
        out.setdefault(role, {})[rest] = value
    return out


def _openssl(*args: str) -> None:
    r = subprocess.run(["openssl", *args], capture_output=True, text=True, umask=0o077)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {r.stderr.strip()}")


def make_ca(out: Path, days: int = DAYS) -> bool:
    """out/ca.pem and ca.key (P-256, CN phtrack-ca); kept when there. True if made now."""
    key, pem = out / "ca.key", out / "ca.pem"
    if key.is_file() and pem.is_file():
        return False
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", str(days * 5),
             "-subj", "/CN=phtrack-ca", "-keyout", str(key), "-out", str(pem),
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    pem.chmod(0o644)
    return True


def make_identity(out: Path, ident: Identity, days: int = DAYS) -> None:
    """out/<dir>/<cn>.key and .pem: a P-256 key and a certificate of the CA, CN and SAN of `ident`,
    for both ends of a link (serverAuth + clientAuth), as make_certs.sh makes them."""
    d = out / ident.directory
    d.mkdir(parents=True, exist_ok=True)
    key, pem = d / f"{ident.cn}.key", d / f"{ident.cn}.pem"
    _openssl("req", "-x509", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
             "-out", str(pem), "-subj", f"/CN={ident.cn}", "-CA", str(out / "ca.pem"), "-CAkey", str(out / "ca.key"),
             "-days", str(days), "-addext", "basicConstraints=critical,CA:FALSE",
             "-addext", "keyUsage=critical,digitalSignature", "-addext", "extendedKeyUsage=serverAuth,clientAuth",
             "-addext", f"subjectAltName={','.join(ident.san)}")
    key.chmod(0o600)
    pem.chmod(0o644)


def generate(description: Path, out: Path, overrides: dict[str, dict[str, str]] | None = None,
             days: int = DAYS) -> tuple[Fleet, bool]:
    """Write the whole fleet into `out`: (the fleet, whether the CA was made now). ConfigError, before
    anything is written, for a bad description, a base config that cannot be read or an unknown --set key."""
    fleet = load_fleet(description)
    bases: dict[Path, str] = {}
    for i, v in enumerate(fleet.vehicles):
        for key in ("controller", "sim"):
            path = getattr(v, key)
            try:
                bases[path] = path.read_text()
            except OSError as e:
                raise ConfigError(f"{description}: [vehicles #{i + 1}] {key}: cannot read {path}: {e.strerror}") from None
    out = Path(out).resolve()
    files = render(fleet, out, bases, overrides)
    out.mkdir(parents=True, exist_ok=True)
    made = make_ca(out, days)
    for ident in identities(fleet):
        make_identity(out, ident, days)
    for rel, text in files.items():
        p = out / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return fleet, made


def add_parser(sub) -> None:
    p = sub.add_parser("fleet-config", help="every config of a fleet (endpoints, TLS identities, access control) "
                       "from a fleet description", description=__doc__.split("\n\n")[0])
    p.add_argument("description", type=Path, metavar="DESC.toml", help="the fleet description (configs/fleet/fleet.toml)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where to write (the CA there is kept)")
    p.add_argument("--set", action="append", default=[], metavar="ROLE.SECTION.KEY=VALUE",
                   help="change a key of every vehicle's controller.toml or sim.toml, e.g. "
                        "controller.watchdog.nav_timeout_s=0.1 or sim.realtime.policy='\"other\"' (repeat)")
    p.add_argument("--days", type=int, default=DAYS, help=f"leaf certificates' validity in days (default {DAYS})")
    p.set_defaults(func=cmd_fleet_config)


def cmd_fleet_config(args: argparse.Namespace) -> int:
    if not 1 <= args.days <= 36500:
        print(f"error: --days {args.days}: must be in [1, 36500]", file=sys.stderr)
        return 2
    try:
        overrides = parse_sets(args.set)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        fleet, made = generate(args.description, args.out, overrides, args.days)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    out = Path(args.out).resolve()
    print(f"fleet {args.description}: vehicles {', '.join(v.name for v in fleet.vehicles)}; operators "
          f"{', '.join(o.name for o in fleet.operators) or '-'}; observers {', '.join(o.name for o in fleet.observers) or '-'}: "
          f"{len(identities(fleet))} keys and certificates, CA {'made' if made else 'kept'}, in {out} "
          f"({time.perf_counter() - t0:.2f} s)")
    print(f"the command line of every process: {out / 'COMMANDS.md'}")
    return 0
