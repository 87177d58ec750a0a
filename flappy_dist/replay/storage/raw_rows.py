"""Rows as they are: what suits values that neither a codebook nor lz4 makes smaller (the
float32 state vectors of MuJoCo tasks, 339,526 distinct values in 20,000 HalfCheetah steps,
which lz4 takes to 103 % of their size). Size bound: exactly the raw bytes."""

from dataclasses import dataclass

import numpy as np

from flappy_dist.replay.storage.parts import RAW, BatchParts


@dataclass(frozen=True, eq=False, slots=True)
class RawRows:
    data: memoryview
    row_bytes: int
    form = RAW

    @staticmethod
    def encode(rows: np.ndarray) -> "RawRows":
        flat = np.ascontiguousarray(rows).reshape(len(rows), -1)
        return RawRows(memoryview(flat.tobytes()), flat.shape[1] * flat.itemsize)

    @property
    def steps(self) -> int:
        return len(self.data) // self.row_bytes if self.row_bytes else 0

    @property
    def nbytes(self) -> int:
        return len(self.data)

    def add_to(self, parts: BatchParts, a: int, b: int) -> None:
        parts.data.append(self.data[a * self.row_bytes : b * self.row_bytes])

    @property
    def layout(self) -> dict[str, int]:
        return {"row_bytes": self.row_bytes}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"data": np.frombuffer(self.data, np.uint8)}

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], row_bytes: int) -> "RawRows":
        data = arrays["data"]
        if row_bytes == 0 or len(data) % row_bytes:
            raise ValueError(f"raw rows: {len(data)} bytes are not rows of {row_bytes}")
        return RawRows(memoryview(data.tobytes()), row_bytes)
