"""The segmentor contract: option models, declared capabilities, and one-line errors for what is not declared."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import run_cli
from torch import nn

from lidarseg_cli.config.presets import list_presets, resolve
from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch, collate
from lidarseg_cli.engine.build import model_options
from lidarseg_cli.engine.chunking import chunked_predict, receptive_field, supports_chunking, tiled_logits
from lidarseg_cli.errors import ConfigError, ExitCode, PluginError
from lidarseg_cli.export.onnx import export_onnx
from lidarseg_cli.models import create_model, get_family
from lidarseg_cli.models.api import (
    SEGMENTOR_API_VERSION,
    Capabilities,
    ModelFamily,
    Segmentor,
    capabilities_of,
)
from lidarseg_cli.models.losses import supervised_loss
from lidarseg_cli.plugins import PluginRegistry

FAMILIES = PluginRegistry().names("models")

SMALL: dict[str, dict[str, Any]] = {  # options that keep a model small; capabilities do not depend on them
    "cylinder3d": {"grid_size": [48, 36, 8]},
    "polarnet": {"grid_size": [48, 36, 8]},
    "cenet": {"width": 512},
}

DECLARED = {  # the capabilities each built-in family declares
    "minkunet": {"tiling", "voxel_profile", "onnx"},
    "spvcnn": {"tiling", "onnx"},
    "cylinder3d": {"point_chunks", "onnx"},
    "polarnet": {"onnx"},
    "cenet": {"range_geometry", "onnx"},
    "frnet": {"range_geometry", "onnx"},
}

WRONG_TYPE = {  # a number option of each built-in family, given a string
    "minkunet": "lovasz_weight",
    "spvcnn": "dropout",
    "cylinder3d": "lovasz_weight",
    "polarnet": "dropout",
    "cenet": "knn_sigma",
    "frnet": "fov_up",
}


def _model(family: str) -> nn.Module:
    fam = get_family(family)
    torch.manual_seed(0)
    return fam.create(fam.default_variant or fam.variant_names()[0], num_classes=19, **SMALL.get(family, {}))


def _declared(caps: Capabilities) -> set[str]:
    return {name for name, value in vars(caps).items() if value is not None and value is not False}


def test_the_built_in_families_are_registered() -> None:
    assert set(DECLARED) <= set(FAMILIES)


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_declares_a_pydantic_option_model(family: str) -> None:
    fam = get_family(family)
    assert fam.options is not None
    with pytest.raises(ConfigError) as info:
        fam.create(fam.variant_names()[0], num_classes=19, bogus=1)
    assert info.value.exit_code == ExitCode.CONFIG == 3
    assert info.value.message.startswith("model.options.bogus: unknown ")
    assert "\n" not in info.value.one_line()


@pytest.mark.parametrize(("family", "option"), sorted(WRONG_TYPE.items()))
def test_a_wrong_option_type_names_its_dotted_path(family: str, option: str) -> None:
    with pytest.raises(ConfigError, match=rf"model\.options\.{option}: Input should be a valid number") as info:
        create_model(family, get_family(family).variant_names()[0], num_classes=19, **{option: "abc"})
    assert info.value.exit_code == 3


@pytest.mark.parametrize("option", [{"voxel_size": True}, {"max_voxels": "10"}, {"input_scale": ["1", 1, 1, 1]}])
def test_bools_and_strings_are_not_numbers(option: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match=rf"model\.options\.{next(iter(option))}"):
        create_model("minkunet", "18-w16", num_classes=19, **option)


def test_every_shipped_preset_s_model_options_validate() -> None:
    """What presets (and the checkpoints made from them) pass a family stays valid."""
    registry = PluginRegistry()
    for info in list_presets():
        config = resolve(info.name, registry=registry).config
        options_model = get_family(config.model.family, registry).options
        assert options_model is not None, config.model.family
        options_model.parse(model_options(config, None, registry=registry))


@pytest.mark.parametrize("family", FAMILIES)
def test_capabilities_declared_by_each_family(family: str) -> None:
    model = _model(family)
    assert isinstance(model, Segmentor) and model.segmentor_api_version <= SEGMENTOR_API_VERSION
    caps = model.capabilities()
    if family in DECLARED:
        assert _declared(caps) == DECLARED[family]
    assert supports_chunking(model) == (caps.tiling is not None or caps.point_chunks is not None)
    if caps.tiling is not None:
        assert receptive_field(model) == caps.tiling.receptive_field >= 0 and caps.tiling.voxel_size > 0
    if caps.range_geometry is not None:
        geometry = caps.range_geometry
        options = geometry.options(geometry.beams, geometry.fov_up, geometry.fov_down)
        rebuilt = create_model(family, get_family(family).variant_names()[0], num_classes=19, **options)
        assert capabilities_of(rebuilt).range_geometry == geometry  # the options select the same geometry
    if caps.onnx is not None:
        assert isinstance(caps.onnx.module(), nn.Module)
        assert caps.onnx.input_names or caps.onnx.preprocess is not None  # () = the preprocessing names them


def test_receptive_fields_of_the_tiled_built_ins() -> None:
    assert receptive_field(create_model("minkunet", "18-w16", num_classes=19)) == 302
    assert receptive_field(create_model("spvcnn", "w16", num_classes=19)) == 302 + 3 * (1 + 16 + 4 + 1)


class Plain(nn.Module):
    """A module that maps a batch to logits and declares nothing (not a Segmentor)."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(4, 3)

    def forward(self, batch: PointBatch) -> torch.Tensor:
        return self.head(batch.points[:, :4])


def _batch(n: int = 50) -> PointBatch:
    torch.manual_seed(0)
    return PointBatch(torch.randn(n, 4) * 10, torch.tensor([0, n]), torch.randint(0, 3, (n,)))


def test_a_model_without_a_capability_gets_a_one_line_error(tmp_path: Path) -> None:
    batch = _batch()
    minkunet = create_model("minkunet", "18-w16", num_classes=19)
    with pytest.raises(ConfigError, match="Plain cannot be exported to ONNX") as info:  # every built-in can
        export_onnx(Plain(), batch, tmp_path / "m.onnx")
    assert "\n" not in info.value.one_line()
    cenet = _model("cenet")
    with pytest.raises(ConfigError, match="CENet does not declare tiled inference"):
        next(iter(tiled_logits(cenet, minkunet.voxelize(batch), batch.points, 10)))
    with pytest.raises(ConfigError, match="declares neither tiled nor point-chunked inference"):
        chunked_predict(Plain(), batch, max_points=None, max_voxels=10)
    with pytest.raises(ConfigError, match="Plain does not declare a range-image geometry"):
        capabilities_of(Plain()).require_range_geometry("Plain")
    with pytest.raises(ConfigError, match="does not declare voxel profiling hooks"):
        capabilities_of(cenet).require_voxel_profile("CENet")


def test_profile_refuses_a_model_without_profiling_hooks() -> None:
    from lidarseg_cli.bench.profile import profile_model

    config = resolve("frnet-semantickitti").config
    with pytest.raises(ConfigError, match="profile needs a model that declares voxel profiling hooks"):
        profile_model(config, None, repeats=1, warmup=0)


class WithLoss(Segmentor, nn.Module):
    """The smallest segmentor: forward and loss; the default training_loss is loss(forward)."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(4, 3)
        self.seen: list[torch.Tensor] = []

    def forward(self, batch: PointBatch) -> torch.Tensor:
        return self.head(batch.points[:, :4])

    def loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        self.seen.append(labels)
        return 2.0 * nn.functional.cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)


def test_the_loss_is_the_contract_s_training_loss() -> None:
    batch = _batch()
    model = WithLoss()
    assert capabilities_of(model) == Capabilities()  # nothing optional by default
    loss = supervised_loss(model, batch)
    assert len(model.seen) == 1 and torch.equal(model.seen[0], batch.labels)
    plain = Plain()
    plain.load_state_dict(model.state_dict())
    assert torch.allclose(loss, 2.0 * supervised_loss(plain, batch))  # a plain module: cross-entropy


def test_a_segmentor_must_implement_forward_and_loss() -> None:
    class NoLoss(Segmentor, nn.Module):
        def forward(self, batch: PointBatch) -> torch.Tensor:
            return batch.points

    with pytest.raises(TypeError, match="loss"):
        NoLoss()  # type: ignore[abstract]


def test_a_family_must_build_segmentors_of_a_supported_version() -> None:
    class Future(WithLoss):
        segmentor_api_version = SEGMENTOR_API_VERSION + 1

    family = ModelFamily(
        name="probe",
        representation="point",
        variants={"plain": lambda num_classes: Plain(), "future": lambda num_classes: Future()},
    )
    with pytest.raises(PluginError, match=r"probe/plain is a Plain, not a lidarseg_cli\.models\.api\.Segmentor"):
        family.create("plain", num_classes=3)
    with pytest.raises(PluginError, match=f"needs segmentor API {SEGMENTOR_API_VERSION + 1}"):
        family.create("future", num_classes=3)


def test_onnx_export_goes_through_the_declared_spec(tmp_path: Path) -> None:
    model = _model("cenet").eval()
    batch = collate([{"points": (torch.randn(500, 4) * 10).numpy()}])
    path = export_onnx(model, batch, tmp_path / "cenet.onnx")
    import onnx

    graph = onnx.load(str(path)).graph
    assert [i.name for i in graph.input] == list(model.capabilities().onnx.input_names)  # type: ignore[union-attr]


def test_the_cli_reports_a_bad_option_with_its_dotted_path(tmp_path: Path) -> None:
    res = run_cli("train", "--preset", "minkunet-18-w16", "--set", "model.options.bogus=1", "--work-dir", str(tmp_path))
    assert res.returncode == 3, res.stderr
    assert "model.options.bogus: unknown MinkUNet option" in res.stderr
    assert "Traceback" not in res.stderr


def test_profile_reaches_a_plugin_family_through_its_declared_hooks(fake_site: Path) -> None:
    """A third-party voxel family (the example tinyvoxel, under another entry-point name) is profiled like MinkUNet."""
    from helpers import make_fake_distribution

    from lidarseg_cli.bench.profile import profile_model

    entry = {"lidarseg.models": {"tinyvoxel-probe": "lidarseg_example.models:voxel_family"}}
    make_fake_distribution(fake_site, "lidarseg-probe", "1.0", entry)
    config = resolve("minkunet-18-w16", ["model.family=tinyvoxel-probe", "model.variant=base"]).config
    doc = profile_model(config, None, voxel_size=0.3, repeats=1, warmup=1)
    assert doc["family"] == "tinyvoxel-probe" and doc["scan"]["voxels"] > 0
    convs = [layer for layer in doc["layers"] if layer["type"] == "Conv3d"]
    assert len(convs) == 2 and all(layer["pairs"] >= doc["scan"]["voxels"] for layer in convs)
    assert doc["memory"]["train_step"]["peak_mb"] > 0
