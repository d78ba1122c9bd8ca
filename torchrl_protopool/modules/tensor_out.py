"""A TensorDictModule whose plain-tensor outputs are set as they are."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

__all__ = ["TensorOutModule"]


class TensorOutModule(TensorDictModule):
    """A :class:`~tensordict.nn.TensorDictModule` that sets its plain-tensor outputs as they are.

    TensorDictModule's writer passes every output through ``TensorDict.from_any``, which
    runs importlib's ``find_spec("pandas")`` each time, most of a student's forward at
    batch 1. Every module the library builds (the student's
    head, the encoder it splits off a teacher) uses this one; a teacher's own modules are
    left as they are.
    """

    def _write_to_tensordict(self, tensordict, tensors, tensordict_out=None, out_keys=None) -> TensorDictBase:
        out_keys = self.out_keys_source if out_keys is None else out_keys
        plain = all(isinstance(t, torch.Tensor) for t in tensors)
        if tensordict_out is not None or self.inplace is not True or len(tensors) != len(out_keys) or not plain:
            return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
        for key, tensor in zip(out_keys, tensors, strict=True):
            tensordict.set(key, tensor)
        return tensordict
