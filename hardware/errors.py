"""One error type for everything a user can meet with sensors and arms.

Every message says what happened *and what to check*, in one sentence, so the CLI and the app can show
``str(err)`` as is.  Drivers never let raw ``SerialException`` / ``OSError`` text reach the user: they
map it with :func:`explain_open_error` / :func:`explain_read_error`.
"""

from __future__ import annotations

import enum
import errno

__all__ = [
    "ErrorKind",
    "HardwareError",
    "explain_open_error",
    "explain_read_error",
    "no_frames_error",
    "silent_error",
]


class ErrorKind(enum.Enum):
    NOT_FOUND = "not_found"  # no such device / path
    PERMISSION = "permission"  # EACCES on the device node
    BUSY = "busy"  # another program holds the port
    NOT_A_PORT = "not_a_port"  # the path exists but is not a tty
    BAD_URL = "bad_url"  # serial_for_url does not understand the URL
    REFUSED = "refused"  # socket:// peer not listening
    DISCONNECTED = "disconnected"  # the port went away while streaming
    GARBAGE = "garbage"  # bytes arrive but never a valid frame: wrong baud or wrong device
    SILENT = "silent"  # the port is open but nothing arrives
    TIMEOUT = "timeout"  # a blocking call waited too long for samples
    DEVICE_FAULT = "device_fault"  # the device itself reports a fault (e.g. a Net F/T status word)
    ARM = "arm"  # arm-side problem (unreachable, protective stop, bad input)
    OTHER = "other"


class HardwareError(Exception):
    """A hardware problem with a user-facing message (``str(err)``) that says what to check."""

    def __init__(self, message: str, kind: ErrorKind = ErrorKind.OTHER, url: str | None = None,
                 cause: BaseException | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.kind = kind
        self.url = url
        self.cause = cause

    def __str__(self) -> str:
        return self.message


def _errno_of(exc: BaseException) -> int | None:
    """The errno behind a pyserial/OS exception, also when pyserial only kept it in the text."""
    for e in (exc, exc.__cause__, exc.__context__):
        if isinstance(e, OSError) and isinstance(e.errno, int):
            return e.errno
    text = str(exc)
    for code in (errno.ENOENT, errno.EACCES, errno.EBUSY, errno.ENOTTY, errno.ENXIO, errno.ENODEV,
                 errno.ECONNREFUSED):
        if f"[Errno {code}]" in text or f"({code}," in text:
            return code
    return None


def explain_open_error(url: str, exc: BaseException, device: str = "sensor") -> HardwareError:
    """Map an exception raised while opening ``url`` to one clear message (what to check)."""
    if isinstance(exc, HardwareError):
        return exc
    code = _errno_of(exc)
    text = str(exc).lower()
    if isinstance(exc, ValueError) and "protocol" in text:
        return HardwareError(
            f"could not open {url}: not a port URL this program knows — use a device path such as "
            f"/dev/ttyUSB0, or a URL such as socket://HOST:PORT or loop://", ErrorKind.BAD_URL, url, exc)
    if code in (errno.ENOENT, errno.ENXIO, errno.ENODEV) or "no such file" in text \
            or "no such device" in text:
        return HardwareError(
            f"could not open {url}: no such device — check the cable and the port name "
            f"(ls /dev/serial/by-id)", ErrorKind.NOT_FOUND, url, exc)
    if code == errno.EACCES or isinstance(exc, PermissionError) or "permission denied" in text:
        return HardwareError(
            f"could not open {url}: permission denied — add your user to the dialout group "
            f"(sudo usermod -aG dialout $USER, then log out and back in)", ErrorKind.PERMISSION, url, exc)
    if code == errno.EBUSY or "busy" in text or "exclusively lock" in text:
        return HardwareError(
            f"could not open {url}: the port is busy — close the other program that uses it "
            f"(find it with: fuser {url})", ErrorKind.BUSY, url, exc)
    if code == errno.ENOTTY or "inappropriate ioctl" in text:
        return HardwareError(
            f"could not open {url}: this is not a serial port — check the port name (ls /dev/serial/by-id)",
            ErrorKind.NOT_A_PORT, url, exc)
    if code == errno.ECONNREFUSED or "refused" in text:
        return HardwareError(
            f"could not connect to {url}: connection refused — check that the device server is running "
            f"and the host and port number", ErrorKind.REFUSED, url, exc)
    if "timed out" in text or "name or service not known" in text or "resolve" in text:
        return HardwareError(
            f"could not connect to {url}: {exc} — check the host name and the network", ErrorKind.REFUSED,
            url, exc)
    return HardwareError(f"could not open {url}: {exc} — check the port name and that the {device} is "
                         f"connected", ErrorKind.OTHER, url, exc)


def explain_read_error(url: str, exc: BaseException, device: str = "sensor") -> HardwareError:
    """A read/write failure on an open port: the device was unplugged (or the server went away)."""
    return HardwareError(
        f"{device} on {url} disconnected ({exc}) — check the USB cable and the power; reconnecting "
        f"automatically", ErrorKind.DISCONNECTED, url, exc)


def no_frames_error(url: str, window_s: float, n_bad: int, device: str, baud: int, what: str,
                    n_bytes: int | None = None) -> HardwareError:
    """Bytes keep arriving but none forms a valid frame/line: typically the wrong baud rate."""
    got = f"{n_bytes} bytes, " if n_bytes is not None else ""
    return HardwareError(
        f"no valid {device} {what} from {url} in the last {window_s:g} s ({got}{n_bad} CRC errors / "
        f"rejects) — "
        f"check the baud rate ({baud}) and that the device is an {device}", ErrorKind.GARBAGE, url)


def silent_error(url: str, window_s: float, device: str) -> HardwareError:
    """The port is open but silent: power, wiring, or the stream was never started."""
    return HardwareError(
        f"no data from {device} on {url} for {window_s:g} s — check the sensor's power and wiring "
        f"(RS-485 A/B), and that no other program stopped the stream", ErrorKind.SILENT, url)
