"""Hecker-7: Hecker et al. (2018)'s camera + route-planner driving model, 7 seconds of commands.

Paper § Learning to Navigate, Experiments: the state-of-the-art steering baseline "has a
separate branch for visual navigational information", and it is given "the same two
concatenated map images" as the trajectory net. So: a camera branch on the RGB frame and a
map branch on the two crops, concatenated and fused by fully connected layers, out to
7 speeds and 7 steering angles (CommandNet, ml/nets/pilotnet.py). Hecker et al. also feed past
frames through an LSTM; the paper's comparison is about the map branch and the command
output, so the camera branch here sees the current frame, as in the paper's description.
Widths are set to the trajectory net's backbone budget (ml/nets/navigator.py).
"""

from __future__ import annotations

from ml.nets.navigator import Backbone, BackboneSpec
from ml.nets.pilotnet import CommandNet

HECKER_SPEC = BackboneSpec(rgb=(16, 36, 52, 80), gray=None, maps=(16, 36, 52, 80), branch_dim=160)


def hecker7(spec: BackboneSpec = HECKER_SPEC) -> CommandNet:
    backbone = Backbone(spec)
    return CommandNet(backbone, spec.fused_dim)
