"""A minimal viser-protocol client: what a browser tab sends and receives, without the browser.

It speaks the real protocol to the real server (msgpack messages in, zstd-framed msgpack batches out):
connects with viser's subprotocol, sends a camera message (a client counts as connected after it), and
records every message the server sends it. The tests use it as a second tab that sends the same messages
the browser's inputs send (GUI updates, button clicks, gizmo drags, scene clicks), including values the
browser's widgets would never produce; ``bench/bench_session.py`` timestamps the frames it receives (the
browser's view of the server, minus the browser's own parsing and rendering).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import msgspec
import viser
import zstandard
from websockets.sync.client import connect

CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 300.0),
          "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800,
          "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)}


class ProtocolClient:
    """``on_frame(t, messages)``, if given, is called in the receiving thread for every frame, with its
    arrival time (``time.perf_counter()``) and its messages (``frame_bytes`` and ``buffer_lengths`` describe
    that frame meanwhile); ``record=False`` keeps no messages."""

    def __init__(self, port: int, on_frame: Callable[[float, list[dict]], None] | None = None,
                 record: bool = True, host: str = "127.0.0.1") -> None:
        self._z = zstandard.ZstdDecompressor()
        self.ws = connect(f"ws://{host}:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          open_timeout=10)
        self.received: list[dict] = []
        self.lock = threading.Lock()
        self._on_frame, self._record = on_frame, record
        self.frame_bytes, self.buffer_lengths = 0, ()
        self.send(CAMERA)
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, message: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(message))

    def _run(self) -> None:
        while not self._stop:
            try:
                frame = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            t = time.perf_counter()
            if not isinstance(frame, bytes):
                continue
            n_inner = int.from_bytes(frame[0:8], "little")
            n_comp = int.from_bytes(frame[8:16], "little")
            inner = self._z.decompress(frame[16:16 + n_comp], max_output_size=n_inner)
            batch = msgspec.msgpack.decode(inner)
            msgs = [m for m in batch.get("messages", ()) if isinstance(m, dict)]
            # the frame being handed to on_frame: its size on the wire and the sizes of the arrays that travel
            # after the msgpack (a message's "__binary_index" placeholders index them)
            self.frame_bytes, self.buffer_lengths = len(frame), tuple(batch.get("binaryBufferLengths", ()))
            if self._on_frame is not None:
                self._on_frame(t, msgs)
            if self._record:
                with self.lock:
                    self.received.extend(msgs)

    # -- what a tab's inputs send -----------------------------------------------------------------------------
    def set_value(self, handle, value) -> None:
        """Type into / tick / choose in a GUI input (or click a button: ``value`` True; a button group:
        the button's label)."""
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": value}})

    def drag(self, name: str, position, wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Grab the transform gizmo ``name``, move it to ``position``, let go."""
        self.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": ""})
        self.send({"type": "TransformControlsUpdateMessage", "name": name, "wxyz": tuple(wxyz),
                   "position": tuple(float(x) for x in position), "owner": ""})
        self.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": ""})

    def click(self, origin, direction) -> None:
        self.send({"type": "ScenePointerMessage", "event_type": "click", "ray_origin": tuple(map(float, origin)),
                   "ray_direction": tuple(map(float, direction)), "screen_pos": ((0.5, 0.5),), "modifier": None})

    # -- what it was sent -----------------------------------------------------------------------------------------
    def last_value(self, handle):
        """The value of a GUI input as this tab last heard it from the server (None if never)."""
        uuid, value = handle._impl.uuid, None
        with self.lock:
            for m in self.received:
                if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid and "value" in m.get("updates", {}):
                    value = m["updates"]["value"]
        return value

    def last_position(self, name: str):
        pos = None
        with self.lock:
            for m in self.received:
                if m.get("type") == "SetPositionMessage" and m.get("name") == name:
                    pos = m["position"]
        return pos

    def close(self) -> None:
        self._stop = True
        self.ws.close()
        self._thread.join(2.0)
