"""Type stubs of the native module (see the docstrings for the details)."""

import os
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

_Path = Union[str, "os.PathLike[str]"]
_Array = npt.ArrayLike

__version__: str
STATE_FIELDS: List[str]

class DomainWarning(UserWarning): ...

class Controller:
    @staticmethod
    def load(path: _Path, *, accept_unchecked: bool = ...) -> "Controller": ...
    @property
    def kind(self) -> str: ...
    @property
    def roll_set_deg(self) -> List[float]: ...
    @property
    def rollout(self) -> Optional[Dict[str, Any]]: ...
    def decide(
        self,
        states: _Array,
        *,
        first_seq: int = ...,
        futures: Optional[int] = ...,
        strict: bool = ...,
        parallel: bool = ...,
    ) -> npt.NDArray[np.float64]: ...

class Policy:
    @staticmethod
    def load(
        path: _Path, *, config: Optional[_Path] = ..., preset: Optional[str] = ..., accept_unchecked: bool = ...
    ) -> "Policy": ...
    @staticmethod
    def from_store(store: _Path, job: str) -> "Policy": ...
    @property
    def roll_set_deg(self) -> List[float]: ...
    @property
    def actions(self) -> npt.NDArray[np.float64]: ...
    @property
    def digest(self) -> str: ...
    @property
    def horizon(self) -> Optional[int]: ...
    @property
    def config_toml(self) -> Optional[str]: ...
    @property
    def config_hash(self) -> str: ...
    @property
    def roll_library_hash(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def crate_version(self) -> str: ...
    @property
    def symmetry(self) -> str: ...
    @property
    def source(self) -> str: ...
    def decide(self, states: _Array, *, strict: bool = ..., parallel: bool = ...) -> npt.NDArray[np.float64]: ...
    def q_values(self, states: _Array, *, strict: bool = ..., parallel: bool = ...) -> npt.NDArray[np.float64]: ...
    def out_of_domain(self, states: _Array, *, parallel: bool = ...) -> Dict[str, np.ndarray]: ...

def cost(
    uav1: _Array,
    uav2: _Array,
    *,
    config: Optional[_Path] = ...,
    preset: Optional[str] = ...,
) -> Dict[str, Union[float, npt.NDArray[np.float64]]]: ...
def simulate(
    policy: Optional[Policy] = ...,
    *,
    steps: int,
    seed: int,
    strategy: str = ...,
    config: Optional[_Path] = ...,
    preset: Optional[str] = ...,
    uncoordinated: Optional[str] = ...,
    rollout_base: str = ...,
    rollout_futures: int = ...,
    rollout_horizon: int = ...,
    rollout_threshold: float = ...,
) -> Dict[str, np.ndarray]: ...
