"""The environment beside OpenVLA's own stack (constraints/openvla.txt): what it pins is what is installed, and
the parts OpenVLA's class builds its vision backbones from (timm ViTs, torchvision under them) work with it.

Runs where timm is installed (CI's OpenVLA environment); elsewhere there is no OpenVLA stack to check.
"""

from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path

import pytest
import torch

timm = pytest.importorskip("timm", reason="the OpenVLA stack (constraints/openvla.txt) is not installed here")

CONSTRAINTS = Path(__file__).resolve().parents[2] / "constraints" / "openvla.txt"


def pins() -> dict[str, str]:
    """``name==version`` lines of the constraints file."""
    found = {}
    for line in CONSTRAINTS.read_text().splitlines():
        match = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)==([^\s#]+)\s*(#.*)?", line)
        if match:
            found[match.group(1).lower()] = match.group(2)
    return found


def test_installed_versions_are_the_pins():
    wanted = pins()
    assert {"torch", "torchvision", "timm", "transformers", "tokenizers"} <= set(wanted)
    installed = {name: metadata.version(name).split("+")[0] for name in wanted}
    assert installed == wanted
    assert int(metadata.version("numpy").split(".")[0]) < 2


@pytest.mark.parametrize("name", ["vit_small_patch14_reg4_dinov2.lvd142m", "vit_base_patch16_siglip_224"])
def test_openvla_backbone_families_build_offline(name):
    """OpenVLA fuses a DINOv2 (with registers) and a SigLIP ViT, made by timm with pretrained=False."""
    backbone = timm.create_model(name, pretrained=False, num_classes=0, img_size=224)
    with torch.no_grad():
        features = backbone.forward_features(torch.zeros(1, 3, 224, 224))
    assert features.shape[0] == 1 and features.shape[-1] == backbone.embed_dim
