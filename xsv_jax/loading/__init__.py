"""Loading checkpoints: PyTorch ``.pth`` and safetensors files, without torch, into Flax params.

One module per job:

* :mod:`~xsv_jax.loading.errors`: the :class:`CheckpointError` hierarchy;
* :mod:`~xsv_jax.loading.files`: which format a file holds (by content);
* :mod:`~xsv_jax.loading.unpickler`: the restricted pickle machine for ``data.pkl``;
* :mod:`~xsv_jax.loading.pth`: the ``torch.save`` zip reader;
* :mod:`~xsv_jax.loading.safetensors_io`: the safetensors reader;
* :mod:`~xsv_jax.loading.lazy`: the lazily read state_dict both readers return;
* :mod:`~xsv_jax.loading.read`: either format, chosen by content;
* :mod:`~xsv_jax.loading.keymap`: the torch key -> Flax path table;
* :mod:`~xsv_jax.loading.params`: state_dict -> params, with one strict report;
* :mod:`~xsv_jax.loading.converted`: the converted-parameters directory and
  :func:`load_pretrained`;
* :mod:`~xsv_jax.loading.hub`: released weights by name (``"lch01/StreamVGGT"``), fetched
  with ``huggingface_hub`` and converted once into a local cache.
"""

from xsv_jax.loading.converted import convert_checkpoint, convert_state_dict, load_params, load_pretrained, save_params
from xsv_jax.loading.errors import (
    CheckpointError,
    CheckpointLimitError,
    CheckpointMismatchError,
    CheckpointNotFoundError,
    CorruptCheckpointError,
    LegacyTorchFormatError,
    NotACheckpointError,
    NotAStateDictError,
    UnsafeCheckpointError,
)
from xsv_jax.loading.hub import HubCheckpointNotFoundError, HubUnavailableError, load_from_hub
from xsv_jax.loading.lazy import LazyStateDict, TensorInfo
from xsv_jax.loading.params import check_tree, flatten, params_to_state_dict, state_dict_to_params, unflatten
from xsv_jax.loading.pth import open_pth, read_pth
from xsv_jax.loading.read import open_checkpoint, read_checkpoint
from xsv_jax.loading.safetensors_io import open_safetensors, read_safetensors

__all__ = [
    "CheckpointError",
    "CheckpointLimitError",
    "CheckpointMismatchError",
    "CheckpointNotFoundError",
    "CorruptCheckpointError",
    "HubCheckpointNotFoundError",
    "HubUnavailableError",
    "LazyStateDict",
    "LegacyTorchFormatError",
    "NotACheckpointError",
    "NotAStateDictError",
    "TensorInfo",
    "UnsafeCheckpointError",
    "check_tree",
    "convert_checkpoint",
    "convert_state_dict",
    "flatten",
    "load_from_hub",
    "load_params",
    "load_pretrained",
    "open_checkpoint",
    "open_pth",
    "open_safetensors",
    "params_to_state_dict",
    "read_checkpoint",
    "read_pth",
    "read_safetensors",
    "save_params",
    "state_dict_to_params",
    "unflatten",
]
