"""Test fixtures of the edge's drop-in contract (edge/nn/tests/fixtures/): two tiny
untrained 5x5 demosaicing models, one per input contract the edge accepts, whose learned
residual is zero, so that their output is exactly their fixed base:

- ``demosaic25_mosaic_only.onnx``: input ``mosaic`` only (the older contract), base
  weighted bilinear: the edge's output must equal the Rust ``wb`` method;
- ``demosaic25_guided.onnx``: inputs ``mosaic`` and ``ppi``, base PPID on the PPI the edge
  computes (``GuidedDemosaic(steer=False)``): the edge's output must equal the Rust ``ppid``
  method;
- ``demosaic25_parts.onnx``: the parts contract of the committed models (outputs
  ``residual`` and ``detail_gate``, ``GuidedDetailDemosaic``) with the gate at 1 (gain 1,
  the gate's bias 40: sigmoid = 1 in float32) and a zero residual, so that the cube the edge
  makes from the parts must equal the Rust ``ppid`` method too.

    python models/tools/fixtures.py edge/nn/tests/fixtures
"""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import export  # noqa: E402
import nets  # noqa: E402


def main() -> None:
    out = sys.argv[1] if len(sys.argv) > 1 else "edge/nn/tests/fixtures"
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)
    mosaic_only = dict(inputs=["mosaic"], outputs=["cube"], n=5)
    for name, fname, m, spec in [
        ("demosaic_nir25", "demosaic25_mosaic_only.onnx", nets.DemosaicLight(5, c=4, blocks=1), mosaic_only),
        ("demosaic_nir25_guided_ppid", "demosaic25_guided.onnx", nets.GuidedDemosaic(5, c=4, blocks=1, steer=False), None),
    ]:
        spec = spec or nets.MODELS[name]
        # up2 is zero-initialised: output = base.
        export.export(name, m.eval(), os.path.join(out, fname), example=export.golden_inputs(name), spec=spec)
    parts = nets.GuidedDetailDemosaic(5, c=4, blocks=1)
    with torch.no_grad():
        parts.gain.fill_(1.0)
        parts.alpha.bias.fill_(40.0)
    export.export("demosaic_nir25", parts.eval(), os.path.join(out, "demosaic25_parts.onnx"))

if __name__ == "__main__":
    main()
