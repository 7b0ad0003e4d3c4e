"""Type stubs of the native module (python/src/lib.rs). Use the `neuraloc` package's API."""

from typing import Any, Callable, Optional, Sequence, Tuple

class NeuralocError(RuntimeError): ...

def build_map(
    dataset_dir: str,
    out: str,
    split: str = "official",
    config: Optional[str] = None,
    models: Optional[str] = None,
    progress: Optional[Callable[[str, int, int, str], Any]] = None,
    iterations: Optional[int] = None,
) -> str: ...
def evaluate(
    map_path: str,
    dataset_dir: str,
    split: str = "official",
    out: Optional[str] = None,
    config: Optional[str] = None,
    models: Optional[str] = None,
    limit: Optional[int] = None,
) -> str: ...
def read_rgb(path: str) -> Tuple[bytes, int, int]: ...
def synth_room(
    out: str,
    seed: int = 0,
    frames: int = 20,
    queries: int = 10,
    width: int = 640,
    height: int = 480,
) -> None: ...

class Localizer:
    def __init__(
        self, map_path: str, config: Optional[str] = None, models: Optional[str] = None
    ) -> None: ...
    def camera(self) -> Tuple[float, float, float, float, int, int]: ...
    def localize(
        self,
        rgb: bytes,
        width: int,
        height: int,
        intrinsics: Sequence[float],
        prior: Optional[Sequence[float]] = None,
    ) -> str: ...
