"""``touchreg sensor {robotiq,ascii,netft}:URL`` — a terminal diagnostic for integrators.

Live mode (default): one status line refreshed ~10 times a second — sensor state, rate, the raw wrench,
the contact signal and state, frame/CRC/resync counters; problems (wrong port, unplugged cable, wrong
baud rate) are printed on their own line with what to check.  Ctrl-C exits cleanly.

``--samples N --json``: print the first N delivered samples as JSON lines
(``{"t":…, "seq":…, "fx":…, "fy":…, "fz":…, "tx":…, "ty":…, "tz":…}``, N and N·m, no bias applied), then one
line of health counters (``{"frames":…, "crc_errors":…, "resyncs":…}``; a Net F/T adds its RDT counters: lost,
duplicates, stale, garbage, status_errors, …), and exit.

URL is anything ``serial.serial_for_url`` accepts: a device path (``/dev/ttyUSB0``,
``/dev/serial/by-id/…``), a pty, ``loop://``, ``socket://HOST:PORT``.  ``fake`` starts a built-in fake device
on a pseudo-terminal, to try the command without hardware.  ``netft:HOST[:PORT][?cpf=…&cpt=…]`` is an ATI
Net F/T over UDP (``touchreg.hardware.netft``); ``netft:fake`` starts a fake one on 127.0.0.1.

Exit codes: 0 done / Ctrl-C, 1 no samples in time, 2 the port could not be opened or a bad argument.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TextIO

import numpy as np
from touchreg.hardware.ascii_sensor import AsciiLineSensor
from touchreg.hardware.contact import ContactConfig, ContactDetector, ContactEventKind, DetectorState
from touchreg.hardware.errors import HardwareError
from touchreg.hardware.fakes import start_fake
from touchreg.hardware.netft import NetFT, parse_netft_spec
from touchreg.hardware.robotiq import FT300_BAUD, RobotiqFT300
from touchreg.hardware.serial_stream import SerialStreamSensor

__all__ = ["add_parser", "main", "run", "parse_spec"]

KINDS = ("robotiq", "ascii", "netft")


def parse_spec(spec: str) -> tuple[str, str]:
    """'robotiq:/dev/ttyUSB0' -> ('robotiq', '/dev/ttyUSB0'); the URL may itself contain ':'."""
    kind, sep, url = spec.partition(":")
    if not sep or kind.lower() not in KINDS or not url:
        raise ValueError(f"sensor must be robotiq:URL or ascii:URL, or netft:HOST (e.g. robotiq:/dev/ttyUSB0, "
                         f"ascii:socket://127.0.0.1:5000, netft:192.168.1.1, robotiq:fake), not {spec!r}")
    if kind.lower() == "netft" and url != "fake":
        parse_netft_spec(url)  # a bad address or option is a usage error here, before anything opens
    return kind.lower(), url


def _direction(text: str) -> tuple[float, float, float] | None:
    t = text.strip().lower()
    if t in ("mag", "magnitude", "any"):
        return None
    axes = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
    if t.lstrip("+-") in axes:
        sign = -1.0 if t.startswith("-") else 1.0
        return tuple(sign * c for c in axes[t.lstrip("+-")])  # type: ignore[return-value]
    parts = [float(p) for p in t.replace(",", " ").split()]
    if len(parts) != 3 or not np.linalg.norm(parts) > 0:
        raise argparse.ArgumentTypeError(
            f"direction must be magnitude, x/-x/y/-y/z/-z or 'dx,dy,dz', not {text!r}")
    return tuple(parts)  # type: ignore[return-value]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``touchreg sensor`` (sets ``func=run``)."""
    p = subparsers.add_parser(
        "sensor", help="live diagnostic of a force/torque sensor (robotiq:URL or ascii:URL)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="{robotiq,ascii,netft}:URL",
                   help="sensor type and port, e.g. robotiq:/dev/ttyUSB0, ascii:/dev/ttyACM0, netft:192.168.1.1, "
                        "robotiq:fake, netft:fake")
    p.add_argument("--baud", type=int, default=None,
                   help=f"baud rate (robotiq default {FT300_BAUD}, ascii default 115200)")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="print the first N samples and exit")
    p.add_argument("--json", action="store_true", help="with --samples: JSON lines, then a health line")
    p.add_argument("--timeout", type=float, default=5.0,
                   help="with --samples: give up after this many seconds without enough samples (default 5)")
    p.add_argument("--duration", type=float, default=None, help="live mode: exit after this many seconds")
    p.add_argument("--direction", type=_direction, default=None, metavar="DIR",
                   help="contact signal: magnitude (default), the approach direction as an axis "
                        "(--direction=-z: note the '=') or dx,dy,dz")
    p.add_argument("--threshold", type=float, default=0.5, help="minimum contact threshold F_min in N (0.5)")
    p.add_argument("--axis", default="z", help="ascii: where a single-number reading goes (default z)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="ascii: multiply forces by this (e.g. 9.81 for kg)")
    p.set_defaults(func=run)
    return p


def _make_sensor(kind: str, url: str, args: argparse.Namespace) -> SerialStreamSensor | NetFT:
    if kind == "netft":
        return NetFT.from_spec(url)
    if kind == "robotiq":
        return RobotiqFT300(url, baudrate=args.baud or FT300_BAUD)
    return AsciiLineSensor(url, baudrate=args.baud or 115200, axis=args.axis, force_scale=args.scale)


def _json_samples(sensor: SerialStreamSensor, n: int, timeout: float, out: TextIO, err: TextIO) -> int:
    printed, last = 0, 0
    deadline = time.monotonic() + timeout
    while printed < n:
        for w in sensor.samples_since(last, raw=True)[: n - printed]:
            out.write(json.dumps({"t": w.t, "seq": w.seq, "fx": w.fx, "fy": w.fy, "fz": w.fz,
                                  "tx": w.tx, "ty": w.ty, "tz": w.tz}) + "\n")
            last = w.seq
            printed += 1
        if printed >= n:
            break
        if time.monotonic() > deadline:
            h = sensor.health()
            out.write(json.dumps(h.counters()) + "\n")
            why = h.last_error or f"sensor state {h.state.value}"
            err.write(f"error: only {printed} of {n} samples within {timeout:g} s: {why}\n")
            return 1
        time.sleep(0.01)
    counters = sensor.health().counters()
    if isinstance(sensor, NetFT):
        counters.update(sensor.rdt_counters())
    out.write(json.dumps(counters) + "\n")
    out.flush()
    return 0


def _live(sensor: SerialStreamSensor, args: argparse.Namespace, out: TextIO) -> int:
    tty = out.isatty()
    det = ContactDetector(ContactConfig(direction=args.direction, f_min=args.threshold, f_max=1e9,
                                        stale_timeout=1e9, drift_tau=None))
    contact_note = "biasing"
    last_err: str | None = None
    last_print = 0.0
    end = None if args.duration is None else time.monotonic() + args.duration
    stop = getattr(args, "stop_event", None)  # tests end the live view on a condition, not a wall-clock guess
    out.write(f"{sensor.device_name} on {sensor.url} — keep the probe still for the bias; Ctrl-C to quit\n")
    while (end is None or time.monotonic() < end) and not (stop is not None and stop.is_set()):
        time.sleep(0.1)
        h = sensor.health()
        for ev in det.poll(sensor):
            if ev.kind is ContactEventKind.ONSET:
                contact_note = f"CONTACT ({ev.force:.2f} N)"
            elif ev.kind is ContactEventKind.RELEASE:
                contact_note = "released"
        if det.state is DetectorState.ARMED and contact_note == "biasing":
            contact_note = f"armed (F_on {det.f_on:.2f} N, noise {det.sigma:.3f} N)"
        if det.state is DetectorState.CONTACT:
            contact_note = f"CONTACT (peak {det.peak_force:.2f} N)"
        if h.last_error != last_err:
            last_err = h.last_error
            if last_err:
                out.write(("\n" if tty else "") + f"[{h.state.value}] {last_err}\n")
        w = sensor.latest(raw=True)
        if w is None:
            line = f"{h.state.value:<12} waiting for data..."
        else:
            line = (f"{h.state.value:<12} {h.rate_hz:6.1f} Hz  F [{w.fx:+8.3f} {w.fy:+8.3f} {w.fz:+8.3f}] N  "
                    f"T [{w.tx:+7.4f} {w.ty:+7.4f} {w.tz:+7.4f}] N·m  {_counters(sensor, h)}  {contact_note}")
        now = time.monotonic()
        if tty:
            out.write("\r\x1b[K" + line)
            out.flush()
        elif now - last_print >= 1.0:
            out.write(line + "\n")
            out.flush()
            last_print = now
    return 0


def _counters(sensor, h) -> str:
    if isinstance(sensor, NetFT):
        c = sensor.rdt_counters()
        return (f"records {c['frames']} lost {c['lost']} dup {c['duplicates']} late {c['stale']} "
                f"garbage {c['garbage'] + c['out_of_window']} status {c['status_errors']}")
    return f"frames {h.frames} crc {h.crc_errors} resync {h.resyncs}"


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    try:
        kind, url = parse_spec(args.spec)
        sensor = None if url == "fake" else _make_sensor(kind, url, args)
    except ValueError as exc:
        err.write(f"error: {exc}\n")
        return 2
    if args.json and args.samples is None:
        err.write("error: --json needs --samples N\n")
        return 2
    fake = None
    if url == "fake":
        fake = start_fake(kind)
        url = fake.url
        err.write(f"started a fake {kind} device at {url}\n")
        sensor = _make_sensor(kind, url, args)
    try:
        sensor.start()
    except HardwareError as exc:
        err.write(f"error: {exc}\n")
        if fake is not None:
            fake.stop()
        return 2
    try:
        if args.samples is not None:
            if args.json:
                return _json_samples(sensor, args.samples, args.timeout, out, err)
            return _plain_samples(sensor, args.samples, args.timeout, out, err)
        return _live(sensor, args, out)
    except KeyboardInterrupt:
        h = sensor.health()
        out.write(f"\nstopped: {h.frames} frames, {h.crc_errors} CRC errors, {h.resyncs} resyncs\n")
        return 0
    finally:
        sensor.stop()
        if fake is not None:
            fake.stop()


def _plain_samples(sensor: SerialStreamSensor, n: int, timeout: float, out: TextIO, err: TextIO) -> int:
    printed, last = 0, 0
    deadline = time.monotonic() + timeout
    while printed < n:
        for w in sensor.samples_since(last, raw=True)[: n - printed]:
            out.write(f"{w.seq:8d} {w.t:.4f}  {w.fx:+9.3f} {w.fy:+9.3f} {w.fz:+9.3f}  "
                      f"{w.tx:+8.4f} {w.ty:+8.4f} {w.tz:+8.4f}\n")
            last, printed = w.seq, printed + 1
        if printed < n and time.monotonic() > deadline:
            err.write(f"error: only {printed} of {n} samples within {timeout:g} s: "
                      f"{sensor.health().last_error or sensor.state.value}\n")
            return 1
        time.sleep(0.01)
    h = sensor.health()
    out.write(f"frames {h.frames}  crc_errors {h.crc_errors}  resyncs {h.resyncs}\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m touchreg.app.sensor_cli``) with the same arguments."""
    parser = argparse.ArgumentParser(prog="touchreg")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["sensor", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
