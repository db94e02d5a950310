"""The magcal core for tracking software: load a calibration bundle, locate and track the magnet.

Counts are float64 arrays in the data's order, sensor 1 first (x, y, z per sensor, as a frame
and a captures CSV carry them); positions are metres and directions unit vectors, in world
axes. Errors of the core raise MagcalError with the core's message; arrays of the wrong shape
raise ValueError.
"""

from os import PathLike
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str
TRACK_CSV_HEADER: str

_Path = Union[str, "PathLike[str]"]
_Vector = npt.ArrayLike
_F64_1 = npt.NDArray[np.float64]
_F64_2 = npt.NDArray[np.float64]

class MagcalError(Exception):
    """An error of the magcal core; its message is the core's (file, row, field or sensor)."""

class Rig:
    """An array as mounted: sensors, readout, link, magnet."""

    @staticmethod
    def load(path: _Path) -> "Rig":
        """Loads and validates a rig file; "default" is the built-in rig."""
    @staticmethod
    def default() -> "Rig":
        """The built-in rig."""
    @property
    def name(self) -> str: ...
    @property
    def sensor_ids(self) -> list[int]: ...
    @property
    def sensor_count(self) -> int: ...
    @property
    def sensor_positions_m(self) -> _F64_2:
        """(sensors, 3), nominal positions."""
    @property
    def baud(self) -> int:
        """The rig's [link] baud rate."""
    def to_toml(self) -> str: ...

class Fix:
    """One fix: where the magnet is, its direction, and how well that is known."""

    @property
    def position_m(self) -> _F64_1:
        """(3,) the magnet's centre."""
    @property
    def direction(self) -> _F64_1:
        """(3,) unit direction of the moment."""
    @property
    def sigma_position_m(self) -> _F64_1:
        """(3,) 1-σ of x, y, z; infinite when not observable."""
    @property
    def sigma_direction_rad(self) -> float: ...
    @property
    def residual_rms_counts(self) -> float: ...
    @property
    def converged(self) -> bool: ...
    @property
    def channels_used(self) -> int: ...
    @property
    def iterations(self) -> int: ...
    @property
    def clipped_channels(self) -> list[int]:
        """Channels (data order) left out at a rail of the readout."""
    @property
    def background_t(self) -> Optional[_F64_1]:
        """(3,) uniform background fitted with the fix (T), when estimated."""

class Fixes:
    """The fixes of Bundle.locate_many, one row per row of counts."""

    @property
    def position_m(self) -> _F64_2:
        """(N, 3)"""
    @property
    def direction(self) -> _F64_2:
        """(N, 3)"""
    @property
    def sigma_position_m(self) -> _F64_2:
        """(N, 3)"""
    @property
    def sigma_direction_rad(self) -> _F64_1: ...
    @property
    def residual_rms_counts(self) -> _F64_1: ...
    @property
    def converged(self) -> npt.NDArray[np.bool_]: ...
    @property
    def clipped_channel_count(self) -> npt.NDArray[np.uintp]: ...
    def __len__(self) -> int: ...

class Bundle:
    """A calibration bundle: the calibrated array tracking software locates with."""

    @staticmethod
    def load(path: _Path, rig: Optional[Rig] = None) -> "Bundle":
        """Loads and validates a bundle. With rig, the bundle must be that rig's (its rails
        then mark clipped readings); without, the built-in rig's when it matches, as
        `magcal locate --bundle`."""
    @staticmethod
    def from_toml(text: str, origin: str = "<string>", rig: Optional[Rig] = None) -> "Bundle": ...
    def to_toml(self) -> str: ...
    @property
    def origin(self) -> str: ...
    @property
    def rig_name(self) -> str: ...
    @property
    def method(self) -> str: ...
    @property
    def moment_am2(self) -> float: ...
    @property
    def sensor_ids(self) -> list[int]: ...
    @property
    def sensor_count(self) -> int: ...
    @property
    def channel_count(self) -> int: ...
    @property
    def rails_known(self) -> bool: ...
    @property
    def working_volume(self) -> str: ...
    @property
    def offsets_counts(self) -> _F64_1:
        """(channels,) what locate subtracts by default."""
    @property
    def noise_counts(self) -> Optional[_F64_1]: ...
    @property
    def excluded_channels(self) -> list[int]: ...
    def field(
        self, position_m: _Vector, direction: _Vector, include_offsets: bool = True
    ) -> _F64_1:
        """(channels,) raw counts predicted with the magnet at position_m along direction
        (offsets included unless include_offsets=False)."""
    def locate(
        self,
        counts: _Vector,
        start: Union[Fix, Tuple[_Vector, _Vector], None] = None,
        offsets: Optional[_Vector] = None,
    ) -> Fix:
        """Locates the magnet in one frame's raw counts (channels,), minus offsets (default
        the bundle's); cold unless start gives a pose to refine from."""
    def locate_many(
        self,
        counts: npt.ArrayLike,
        offsets: Optional[npt.ArrayLike] = None,
        warm: bool = False,
    ) -> Fixes:
        """Locates every row of counts (N, channels) with the GIL released, as `magcal
        locate` does; warm=True starts each row from the last converged fix."""

class Frame:
    """One sample of every channel as the firmware sends it (3 counts per sensor)."""

    def __init__(
        self, seq: int, counts: Union[npt.NDArray[np.uint16], Sequence[int]], device_time_us: int = 0
    ) -> None: ...
    @property
    def seq(self) -> int: ...
    @property
    def device_time_us(self) -> int: ...
    @property
    def counts(self) -> npt.NDArray[np.uint16]: ...
    @property
    def sensor_count(self) -> int: ...
    def encode(self, rig: Optional[Rig] = None) -> bytes:
        """The frame as rig's [link] carries it (default: v1 bytes, SPEC §9)."""

class FrameDecoder:
    """Bytes from the link in, frames out: the decoder the rig's [link] picks."""

    def __init__(self, rig: Optional[Rig] = None) -> None: ...
    def feed(self, data: bytes) -> list[Frame]: ...
    def reset_link(self) -> None: ...
    @property
    def frames(self) -> int: ...
    @property
    def baud(self) -> int: ...
    @property
    def format(self) -> str:
        """"v1" or "text"."""

class TrackFix:
    """One frame's result; state is "fix", "not_converged", "no_magnet" or "baseline"."""

    @property
    def seq(self) -> int: ...
    @property
    def t_s(self) -> float: ...
    @property
    def state(self) -> str: ...
    @property
    def converged(self) -> bool: ...
    @property
    def fix(self) -> Optional[Fix]: ...
    @property
    def reduced_chi2(self) -> float: ...
    @property
    def no_magnet_threshold(self) -> float: ...
    def to_json(self) -> str:
        """The line `magcal track --format jsonl` writes for this frame."""
    def to_csv_row(self) -> str: ...

class Tracker:
    """Live tracking with the core's rule, re-zeroing as `magcal track` does."""

    def __init__(
        self,
        bundle: Bundle,
        *,
        baseline_seconds: Optional[float] = None,
        follow_no_magnet: bool = False,
        rezero_time_constant_s: float = 2.0,
        estimate_background: bool = False,
        source_name: Optional[str] = None,
    ) -> None: ...
    def push(self, frame: Union[Frame, _Vector], t_s: Optional[float] = None) -> TrackFix:
        """Locates one frame (a Frame or raw counts) that arrived at t_s (default: seconds
        since the tracker was made)."""
    def start_baseline(self, seconds: float) -> None: ...
    def reset(self) -> None: ...
    @property
    def offsets_counts(self) -> _F64_1: ...
    @property
    def no_magnet_threshold(self) -> float: ...
    @property
    def baseline_progress(self) -> Optional[float]: ...
    @property
    def last_baseline(self) -> Optional[Tuple[int, float, float]]:
        """(frames, seconds, offset change rms counts) of the last finished baseline."""
    @property
    def background_t(self) -> Optional[_F64_1]: ...

class Captures:
    """Captures as arrays, one row per capture, channels sensor 1 first."""

    @property
    def mean_counts(self) -> _F64_2: ...
    @property
    def std_counts(self) -> _F64_2: ...
    @property
    def kinds(self) -> list[str]: ...
    @property
    def position_m(self) -> _F64_2: ...
    @property
    def direction(self) -> _F64_2: ...
    @property
    def n_frames(self) -> npt.NDArray[np.uint32]: ...
    @property
    def t_s(self) -> _F64_1: ...
    @property
    def sensor_count(self) -> int: ...
    def __len__(self) -> int: ...

class Session:
    """A calibration session folder, opened read-only."""

    @staticmethod
    def open(dir: _Path) -> "Session": ...
    @property
    def dir(self) -> str: ...
    @property
    def name(self) -> str: ...
    @property
    def rig(self) -> Rig: ...
    @property
    def warnings(self) -> list[str]: ...
    @property
    def captures(self) -> Captures:
        """The captures that count (each step's latest, and the held-out tests)."""
    @property
    def all_rows(self) -> Captures: ...
    @property
    def exclusions(self) -> Any:
        """exclusions.toml as {"items": [{"target": {...}, "reason": ...}, ...]}."""
    @property
    def fits(self) -> list[dict[str, Any]]: ...
    @property
    def active_fit_id(self) -> Optional[int]: ...
    def bundle(self, fit_id: Optional[int] = None) -> Bundle: ...

def simulate(
    rig: Optional[Rig],
    seed: int,
    out: _Path,
    *,
    protocol: Optional[_Path] = None,
    test_poses: int = 33,
    frames: Optional[int] = None,
    faults: bool = False,
    real_bench: bool = False,
) -> Session:
    """Simulates a whole calibration session on the virtual rig into out, and opens it."""
