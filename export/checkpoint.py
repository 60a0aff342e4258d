"""A trained marker's weights and everything its export needs, saved beside the model file.

``markerdepth train`` writes ``RUN/checkpoint.pt`` next to ``RUN/marker.onnx``; ``markerdepth
export`` rebuilds a model file from it (another opset, another precision) without training
again. The file is a plain ``torch.save`` of tensors, numbers, strings and lists only, read
back with ``torch.load(weights_only=True)`` (no pickled code runs at load):

    {"format": "markerdepth-checkpoint", "version": 1,
     "regressor": {"args": {"width_m", "height_m", "hidden"}, "state": state_dict},
     "proposer": {"widths": [...], "state": state_dict} | None,
     "patch_net": {"widths": [...], "state": state_dict} | None,
     "metadata": <the model file's metadata as training built it, before export adds io
                  and the graph checksum>}
"""
from __future__ import annotations

import io
from pathlib import Path

from markerdepth.atomic import atomic_write_bytes
from markerdepth.errors import ModelFileError

CHECKPOINT_FORMAT = "markerdepth-checkpoint"
VERSION = 1
FILE_NAME = "checkpoint.pt"


def save_checkpoint(path, model, metadata: dict, proposer=None, patch_net=None) -> Path:
    """Write the checkpoint of a trained ``RangeRegressor`` (and the detector networks)
    atomically to ``path``."""
    import torch

    def net(m):
        return None if m is None else {"widths": list(m.widths), "state": m.state_dict()}

    hidden = int(model.mlp[0].out_features)
    ckpt = {"format": CHECKPOINT_FORMAT, "version": VERSION,
            "regressor": {"args": {"width_m": model.width_m, "height_m": model.height_m, "hidden": hidden},
                          "state": model.state_dict()},
            "proposer": net(proposer), "patch_net": net(patch_net), "metadata": metadata}
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def load_checkpoint(path):
    """``(regressor, proposer or None, patch network or None, metadata)`` from a checkpoint,
    in eval mode. A missing, foreign or damaged file raises ``ModelFileError`` naming it."""
    import torch

    from markerdepth.models.proposer import MarkerProposer, PatchRefiner
    from markerdepth.models.regressor import RangeRegressor

    p = Path(path)
    if p.is_dir():
        p = p / FILE_NAME
    if not p.is_file():
        raise ModelFileError(f"{p}: no checkpoint there (markerdepth train writes RUN/{FILE_NAME})")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a damaged or foreign file
        raise ModelFileError(f"{p}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ModelFileError(f"{p}: not a markerdepth checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})")
    if ckpt.get("version") != VERSION:
        raise ModelFileError(f"{p}: checkpoint version {ckpt.get('version')!r}; this markerdepth reads version {VERSION}")
    try:
        reg = ckpt["regressor"]
        model = RangeRegressor(**reg["args"])
        model.load_state_dict(reg["state"])
        nets = []
        for key, cls in (("proposer", MarkerProposer), ("patch_net", PatchRefiner)):
            entry = ckpt.get(key)
            if entry is None:
                nets.append(None)
                continue
            m = cls(tuple(entry["widths"]))
            m.load_state_dict(entry["state"])
            nets.append(m.eval())
        metadata = dict(ckpt["metadata"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ModelFileError(f"{p}: damaged checkpoint ({type(e).__name__}: {e})") from None
    if (nets[0] is None) != (nets[1] is None):
        raise ModelFileError(f"{p}: damaged checkpoint (one detector network without the other)")
    return model.eval(), nets[0], nets[1], metadata
