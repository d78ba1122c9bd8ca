"""Where the networks run: one rule for every entry point that takes a ``device``."""

from __future__ import annotations

import torch

__all__ = ["resolve_device"]


def resolve_device(device: torch.device | str | None = None) -> torch.device:
    """``device`` as a :class:`torch.device`; ``None`` means cuda when available, else cpu.

    A CUDA device on a machine without one is refused here, with the fix, rather than by
    the first tensor moved there.

    Examples:
        >>> from torchrl_protopool.devices import resolve_device
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device().type in ("cpu", "cuda")
        True
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as err:
        raise ValueError(f"unknown device {device!r}: use e.g. 'cpu', 'cuda' or 'cuda:1' ({err}).") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} was asked but torch sees no CUDA GPU here: use device 'cpu'.")
    return resolved
