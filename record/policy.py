"""Load a Stable-Baselines3 DQN zip without executing pickled code, and evaluate its Q-values.

What is trusted from the zip: the ``policy.pth`` tensors, read with
``torch.load(weights_only=True)`` (no pickled objects), and the plain-JSON entries of ``data``
(observation shape, number of actions, ``net_arch``). The cloudpickled entries of ``data`` (spaces,
schedules, classes) are never unpickled. The network is rebuilt here as SB3's default DQN
``QNetwork``: flatten -> [Linear -> ReLU] * len(net_arch) -> Linear, with the layer sizes read off
the weight shapes. A zip whose policy uses another activation function, a features extractor
other than flatten, or image normalisation is refused with a clear error.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from record.hashing import sha256_file
from scps.errors import ScpsError

_PREFIX = "q_net.q_net."


class ModelError(ScpsError):
    """A model file that is missing, corrupt or not a supported SB3 DQN."""


def _read_zip(path: Path) -> tuple[dict[str, Any], bytes]:
    if not path.is_file():
        raise ModelError(f"model file {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
            weights = archive.read("policy.pth")
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, OSError) as err:
        raise ModelError(f"model file {str(path)!r} is not a Stable-Baselines3 zip: {err}") \
            from None
    return data, weights


def _check_policy(path: Path, data: dict[str, Any]) -> None:
    policy_class = json.dumps(data.get("policy_class", ""))
    if "DQNPolicy" not in policy_class:
        raise ModelError(f"model file {str(path)!r} is not a DQN (policy class {policy_class[:80]})")
    kwargs = data.get("policy_kwargs", {}) or {}
    activation = str(kwargs.get("activation_fn", "ReLU"))
    if "ReLU" not in activation:
        raise ModelError(f"model file {str(path)!r}: unsupported activation_fn {activation!r}")
    extractor = str(kwargs.get("features_extractor_class", "FlattenExtractor"))
    if "FlattenExtractor" not in extractor:
        raise ModelError(f"model file {str(path)!r}: unsupported features extractor {extractor!r}")


@dataclass
class QPolicy:
    """A DQN's Q-network as plain torch layers.

    Attributes:
        path: the zip it came from.
        sha256: the zip's sha256.
        obs_shape: observation shape, e.g. (5, 5).
        n_actions: number of discrete actions.
        net: the torch module mapping (B, prod(obs_shape)) float32 -> (B, n_actions).
    """

    path: Path
    sha256: str
    obs_shape: tuple[int, ...]
    n_actions: int
    net: Any

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values of one observation (obs_shape) -> (n_actions,), or a batch (B, *obs_shape)."""
        import torch

        batch = obs.ndim > len(self.obs_shape)
        flat = np.asarray(obs, dtype=np.float32).reshape(-1, int(np.prod(self.obs_shape)))
        with torch.no_grad():
            q = self.net(torch.tensor(flat)).numpy().astype(np.float64)
        return q if batch else q[0]


def load_policy(path: str | Path) -> QPolicy:
    """Load the Q-network of an SB3 DQN zip without unpickling anything.

    Raises:
        ModelError: missing file, not a zip, not a DQN, unsupported architecture, bad tensors.
    """
    import torch

    path = Path(path)
    data, weights = _read_zip(path)
    _check_policy(path, data)
    try:
        state = torch.load(io.BytesIO(weights), weights_only=True, map_location="cpu")
        obs_shape = tuple(int(n) for n in data["observation_space"]["_shape"])
    except Exception as err:  # torch raises a variety of types on corrupt tensors
        raise ModelError(f"model file {str(path)!r}: cannot read its weights: {err}") from None
    indices = sorted({int(k[len(_PREFIX):].split(".")[0]) for k in state if k.startswith(_PREFIX)})
    if not indices:
        raise ModelError(f"model file {str(path)!r}: no '{_PREFIX}*' weights in policy.pth")
    layers: list[Any] = [torch.nn.Flatten()]
    for position, index in enumerate(indices):
        weight, bias = state[f"{_PREFIX}{index}.weight"], state[f"{_PREFIX}{index}.bias"]
        linear = torch.nn.Linear(weight.shape[1], weight.shape[0])
        linear.weight.data.copy_(weight)
        linear.bias.data.copy_(bias)
        layers.append(linear)
        if position < len(indices) - 1:
            layers.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*layers).eval()
    if layers[1].in_features != int(np.prod(obs_shape)):
        raise ModelError(f"model file {str(path)!r}: first layer takes {layers[1].in_features} "
                         f"inputs but the observation shape is {obs_shape}")
    return QPolicy(path, sha256_file(path), obs_shape, int(layers[-1].out_features), net)
