"""TensorBoard event files of a control run's per-round metrics (``--tensorboard``), written without TensorFlow."""

from __future__ import annotations

from pathlib import Path

from mcrl.control._rounds import RoundMetrics

TENSORBOARD = "tensorboard"


TENSORBOARD_TAGS = ("mean_return", "return_variance", "mean_length", "n_truncated", "epsilon")


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord frames use."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _crc32c_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


CRC32C_TABLE = _crc32c_table()


def masked_crc(data: bytes) -> int:
    """TFRecord's masked CRC: ``rotate_right(crc32c, 15) + 0xa282ead8`` (mod 2^32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tfrecord(data: bytes) -> bytes:
    """One TFRecord: ``uint64 length, uint32 masked_crc(length), data, uint32 masked_crc(data)``, little-endian."""
    import struct

    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data))


def varint(n: int) -> bytes:
    out = bytearray()
    n &= 0xFFFFFFFFFFFFFFFF  # int64 two's complement, as protobuf encodes negative varints
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def event_message(wall_time: float, step: int, *, file_version: str | None = None,
                  scalars: dict[str, float] | None = None) -> bytes:
    """A ``tensorflow.Event`` protobuf: wall_time (1, double), step (2, int64), file_version (3, string) or
    summary (5, Summary of Value{tag (1, string), simple_value (2, float)})."""
    import struct

    def field(number: int, payload: bytes) -> bytes:  # length-delimited (wire type 2)
        return varint(number << 3 | 2) + varint(len(payload)) + payload

    message = varint(1 << 3 | 1) + struct.pack("<d", wall_time) + varint(2 << 3 | 0) + varint(step)
    if file_version is not None:
        message += field(3, file_version.encode())
    if scalars:
        values = b"".join(field(1, field(1, tag.encode()) + varint(2 << 3 | 5) + struct.pack("<f", value))
                          for tag, value in scalars.items())
        message += field(5, values)
    return message


class TensorBoardWriter:
    """Scalar events of each round in ``run_dir/tensorboard/events.out.tfevents.*`` (TensorBoard's format, no
    TensorFlow needed): tags ``mcrl/<metric>`` at step = episodes played. Appended and flushed round by round; a
    resumed run writes a new file (TensorBoard reads every file of the folder, and the replayed rounds carry the
    same steps)."""

    def __init__(self, run_dir: Path) -> None:
        import socket
        import time

        folder = Path(run_dir) / TENSORBOARD
        folder.mkdir(exist_ok=True)
        wall = time.time()
        self.path = folder / f"events.out.tfevents.{int(wall)}.{socket.gethostname()}.{len(list(folder.iterdir()))}"
        self.file = open(self.path, "ab")  # noqa: SIM115 (closed by close())
        self.file.write(tfrecord(event_message(wall, 0, file_version="brain.Event:2")))
        self.file.flush()

    def write(self, metrics: RoundMetrics) -> None:
        import time

        scalars = {f"mcrl/{tag}": float(getattr(metrics, tag)) for tag in TENSORBOARD_TAGS}
        self.file.write(tfrecord(event_message(time.time(), metrics.episodes, scalars=scalars)))
        self.file.flush()

    def close(self) -> None:
        self.file.close()
