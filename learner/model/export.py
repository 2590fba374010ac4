"""Export a policy for a real-time loop without this package: ONNX or TorchScript.

The exported model takes ``t`` (B,) [s] and ``x`` (B, n) (float32) and returns ``u`` (B, m);
the input scaling, u_d, the output bounds and the head (the LQR-residual head's gain table and
anchor, computed per row) are baked in.  Metadata (problem, n, m, T) is
stored in the ONNX model's metadata_props / the TorchScript file's extra files.
"""
from __future__ import annotations

import json
import os

import torch
from torch import nn

from learner.model.policy import Policy
from factory.common.files import check_output, atomic_write


class ExportWrapper(nn.Module):
    """u = pi(t, x) with plain tensor ops (:meth:`Policy.control`): t (B,), x (B, n) -> u (B, m)."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy.float().eval()

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.policy.control(t, x)


def metadata(policy: Policy) -> dict[str, str]:
    return {"problem": json.dumps(policy.problem_desc), "n": str(policy.n), "m": str(policy.m), "head": policy.head,
            "T": repr(policy.T), "inputs": "t (B,) float32 [s], x (B, n) float32",
            "outputs": "u (B, m) float32"}


FORMATS = {"onnx": ".onnx", "torchscript": ".ts"}  # format -> default file suffix
DEFAULT_FORMAT = "onnx"


def export_policy(policy: "Policy | str", out: str, fmt: str = "onnx", opset: int | None = None) -> str:
    """Write ``policy`` (a Policy or checkpoint path) to ``out`` as ``onnx`` or ``torchscript``.

    The format and the output path (not a device or directory, its folder must exist) are
    checked before the policy is read; the file is written atomically (a full disk leaves no
    partial file and raises factory.common.files.DiskFull).  Returns ``out``."""
    import logging
    import warnings


    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose {', '.join(FORMATS)})")
    check_output(out, "exported model")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        level = logging.getLogger("torch.onnx").level
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        try:
            return _export(policy, out, fmt, opset)
        finally:
            logging.getLogger("torch.onnx").setLevel(level)


def _export(policy, out, fmt, opset):
    if not isinstance(policy, Policy):
        policy = Policy.load(policy)
    wrap = ExportWrapper(policy)
    B = 3
    t = torch.linspace(0.0, policy.T, B)
    x = 0.5 * (policy.x_lb + policy.x_ub).expand(B, policy.n).clone()
    out = os.fspath(out)
    if fmt == "torchscript":
        with torch.no_grad():
            traced = torch.jit.trace(wrap, (t, x))
        with atomic_write(out, "exported model") as tmp:
            torch.jit.save(traced, tmp, _extra_files={"oclearn.json": json.dumps(metadata(policy))})
        return out
    import onnx

    kw = {} if opset is None else {"opset_version": opset}
    batch = torch.export.Dim("batch", min=1)
    with torch.no_grad():
        prog = torch.onnx.export(wrap, (t, x), dynamo=True, input_names=["t", "x"], output_names=["u"],
                                 dynamic_shapes={"t": {0: batch}, "x": {0: batch}}, verbose=False, **kw)
    model = prog.model_proto
    for k, v in metadata(policy).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    with atomic_write(out, "exported model") as tmp:
        onnx.save(model, tmp)
    return out
