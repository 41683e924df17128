"""Term registry, entry-point plugins, config forms, ablation recipes and input validation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import yaml
from omegaconf import OmegaConf

import gpa_adapt
from gpa_adapt.errors import ConfigError, DataError
from gpa_adapt.geometry import make_se3
from gpa_adapt.losses import (
    GPALoss,
    clear_plugin_cache,
    default_loss_config,
    get_loss_term,
    list_loss_terms,
    register_loss_term,
)
from gpa_adapt.losses import registry as registry_module

ABLATIONS = Path(gpa_adapt.__file__).parent / "recipes" / "ablations"
FAKE_PLUGIN = Path(__file__).parent / "fake_plugin"


def plane_batch(frames: int = 3, height: int = 16, width: int = 24, seed: int = 0) -> dict:
    """Fronto-parallel textured plane at 5 m, camera sliding 0.1 m per frame along x."""
    g = torch.Generator().manual_seed(seed)
    texture = torch.rand(1, 3, height, width * 2, generator=g)
    K = torch.tensor([[[40.0, 0.0, width / 2 - 0.5], [0.0, 40.0, height / 2 - 0.5], [0.0, 0.0, 1.0]]])
    shift = 40.0 * 0.1 / 5.0  # pixels per frame
    images = torch.stack(
        [torch.roll(texture, shifts=-round(shift * i), dims=-1)[..., :width] for i in range(frames)], dim=1
    )
    poses = torch.stack(
        [
            make_se3(torch.eye(3), torch.tensor([0.1 * i * shift / round(shift), 0.0, 0.0]))
            for i in range(frames)
        ]
    )
    return {
        "images": images,
        "depth": torch.full((1, frames, height, width), 5.0),
        "poses": poses[None],
        "intrinsics": K,
    }


@pytest.fixture
def scratch_registry(monkeypatch: pytest.MonkeyPatch):
    """Let a test register terms without leaking them into other tests."""
    monkeypatch.setattr(registry_module, "_REGISTRY", dict(registry_module._REGISTRY))
    monkeypatch.setattr(registry_module, "_PLUGINS", None)
    yield
    clear_plugin_cache()


def test_builtin_terms_are_listed() -> None:
    names = list_loss_terms()
    for name in (
        "photo",
        "geo",
        "decay",
        "min_select",
        "automask",
        "conf",
        "smooth",
        "cycle",
        "pose_smooth",
        "intrinsics",
    ):
        assert name in names
    assert get_loss_term("photo").kind == "pixel"
    assert "min_select" in list_loss_terms(kind="aggregation")
    assert gpa_adapt.GPALoss is GPALoss and gpa_adapt.list_loss_terms is list_loss_terms


def test_duplicate_registration_raises_unless_override(scratch_registry) -> None:
    def term(ctx):
        return ctx.batch.depth.mean()

    with pytest.raises(ConfigError, match="already registered"):
        register_loss_term("photo", term)
    register_loss_term("photo", term, kind="scalar", override=True)
    assert get_loss_term("photo").factory is term
    with pytest.raises(ConfigError, match="kind must be one of"):
        register_loss_term("weird", term, kind="banana")


def test_custom_terms_work_end_to_end(scratch_registry) -> None:
    calls = []

    @register_loss_term("warp_l2", kind="pixel")
    def warp_l2(ctx, scale: float = 1.0):
        calls.append(scale)
        return scale * ((ctx.warped - ctx.target_images) ** 2).mean(dim=2)

    @register_loss_term("depth_prior")
    class DepthPrior(torch.nn.Module):
        def __init__(self, target: float = 5.0) -> None:
            super().__init__()
            self.target = target

        def forward(self, ctx):
            return (ctx.batch.depth.mean() - self.target) ** 2

    batch = plane_batch()
    base = GPALoss.from_config({"terms": {"smooth": {"weight": 0}}})(batch)
    loss = GPALoss.from_config(
        {
            "terms": {
                "smooth": {"weight": 0},
                "warp_l2": {"weight": 0.5, "scale": 2.0},
                "depth_prior": {"weight": 3.0, "target": 4.0},
            }
        }
    )
    out = loss(batch)
    assert calls == [2.0]
    assert out.parts["depth_prior"].item() == pytest.approx(1.0)
    assert out.parts["warp_l2"].item() > 0
    assert out.total.item() > base.total.item() + 3.0 - 1e-6
    with pytest.raises(
        ConfigError, match=r"unknown recipe key loss\.terms\.warp_l2\.sclae; did you mean 'scale'"
    ):
        GPALoss.from_config({"terms": {"warp_l2": {"weight": 1.0, "sclae": 2.0}}})

    @register_loss_term("bad_shape", kind="pixel")
    def bad_shape(ctx):
        return ctx.batch.depth

    with pytest.raises(ConfigError, match="bad_shape"):
        GPALoss.from_config({"terms": {"bad_shape": {}}})(batch)


def write_dist_info(root: Path, lines: list[str]) -> None:
    info = root / "gpa_fake_terms-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: gpa-fake-terms\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[gpa_adapt.loss_terms]\n" + "\n".join(lines) + "\n")


def test_entry_point_plugin_is_discovered_lazily(
    scratch_registry, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    write_dist_info(
        tmp_path, ["mean_depth = gpa_fake_terms:mean_depth", "broken_term = gpa_no_such_module:term"]
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(FAKE_PLUGIN))
    clear_plugin_cache()
    assert "mean_depth" in list_loss_terms() and "broken_term" in list_loss_terms()
    out = GPALoss.from_config({"terms": {"mean_depth": {"weight": 2.0, "target": 3.0}}})(plane_batch())
    assert out.parts["mean_depth"].item() == pytest.approx(4.0)
    assert get_loss_term("mean_depth").kind == "scalar"
    with pytest.raises(ConfigError, match=r"broken_term.*gpa_no_such_module:term.*ModuleNotFoundError"):
        GPALoss.from_config({"terms": {"broken_term": {}}})


def test_unknown_term_names_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown loss term 'phtoo'.*photo"):
        GPALoss.from_config([{"name": "phtoo"}])


def test_default_objective_and_config_forms() -> None:
    default = GPALoss()
    assert set(default.terms) == {
        "photo",
        "geo",
        "decay",
        "automask",
        "conf",
        "smooth",
        "cycle",
        "pose_smooth",
        "intrinsics",
    }
    assert default.weights == GPALoss.from_config(default_loss_config()).weights
    assert GPALoss.from_config({}).weights == default.weights
    listed = GPALoss.from_config(
        [{"name": "photo", "weight": 1.0, "ssim_weight": 0.0}, {"name": "geo", "weight": 0.2}]
    )
    assert list(listed.terms) == ["photo", "geo"] and listed.ssim_weight == 0.0
    off = GPALoss.from_config({"terms": {"geo": {"weight": 0}, "automask": {"enabled": False}}})
    assert "geo" not in off.terms and "automask" not in off.terms
    omega = GPALoss.from_config(
        OmegaConf.create({"aggregation": {"mode": "mean"}, "sampling": {"num_anchors": 2}})
    )
    assert omega.aggregator.mode == "mean" and omega.sampling["num_anchors"] == 2
    batch = plane_batch()
    a, b = default(batch), GPALoss.from_config(default_loss_config())(batch)
    torch.testing.assert_close(a.parts["recon"], b.parts["recon"])


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        ({"term": {}}, r"unknown recipe key loss\.term; did you mean 'terms'"),
        ({"sampling": {"anchor_count": 3}}, r"unknown recipe key loss\.sampling\.anchor_count"),
        (
            {"terms": {"photo": {"weight": -0.5}}},
            r"loss\.terms\.photo\.weight=-0\.5: expected a finite number >= 0",
        ),
        ({"terms": {"geo": {"weight": float("nan")}}}, r"loss\.terms\.geo\.weight=nan"),
        ({"terms": {"smooth": {"weigth": 1.0}}}, r"loss\.terms\.smooth\.weigth; .*takes no options"),
        ({"aggregation": {"mode": "median"}}, "aggregation.mode"),
        ({"terms": {"photo": {"ssim_weight": 2.0}}}, "ssim_weight"),
        ({"terms": {"geo": {"weight": "heavy"}}}, "geo.weight"),
        ({"terms": {"geo": {"enabled": "yes"}}}, "geo.enabled"),
        ({"terms": [{"weight": 1.0}]}, r"terms\[0\]"),
        ({"terms": {"min_select": {}}}, "aggregation"),
    ],
)
def test_bad_configs_raise(cfg: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        GPALoss.from_config(cfg)


EXPECTED_ABLATIONS = {
    "adjacent_pairs_only": lambda loss: loss.sampling["mode"] == "adjacent",
    "mean_aggregation": lambda loss: loss.aggregator.mode == "mean",
    "no_depth_consistency": lambda loss: "geo" not in loss.terms and loss.terms["photo"].geometric_weighting,
    "two_nearest_sources": lambda loss: loss.sampling["max_sources"] == 2,
    "softmin_aggregation": lambda loss: loss.aggregator.mode == "softmin" and loss.aggregator.tau == 0.02,
    "no_automask": lambda loss: "automask" not in loss.terms,
    "no_geometric_weighting": lambda loss: not loss.terms["photo"].geometric_weighting,
    "forward_only": lambda loss: loss.sampling["lambda_rev"] == 0.0,
    "no_smoothness": lambda loss: "smooth" not in loss.terms,
    "l1_only": lambda loss: loss.ssim_weight == 0.0,
}


def test_there_are_ten_ablation_recipes() -> None:
    assert sorted(p.stem for p in ABLATIONS.glob("*.yaml")) == sorted(EXPECTED_ABLATIONS)


@pytest.mark.parametrize("name", sorted(EXPECTED_ABLATIONS))
def test_ablation_recipe_switches_exactly_its_component(name: str) -> None:
    data = yaml.safe_load((ABLATIONS / f"{name}.yaml").read_text())
    assert data["defaults"] == ["kitti"]
    loss = GPALoss.from_config(data["loss"])
    assert EXPECTED_ABLATIONS[name](loss)
    default = GPALoss()
    changed = {
        k for k in set(default.weights) | set(loss.weights) if default.weights.get(k) != loss.weights.get(k)
    }
    assert changed <= {"geo", "automask", "smooth"}
    others = {n: check for n, check in EXPECTED_ABLATIONS.items() if n != name}
    assert not any(check(loss) for check in others.values()), "an ablation must not switch other components"


def test_ablation_recipes_load_through_the_recipe_loader() -> None:
    recipe_module = pytest.importorskip("gpa_adapt.recipe")
    recipe = recipe_module.load_recipe("ablations/softmin_aggregation", check_components=False)
    loss = GPALoss.from_config(dict(recipe.loss))
    assert loss.aggregator.mode == "softmin"


def test_batch_validation_errors() -> None:
    batch = plane_batch()
    loss = GPALoss()
    with pytest.raises(DataError, match="missing"):
        loss({k: v for k, v in batch.items() if k != "depth"})
    with pytest.raises(DataError, match=r"batch\['poses'\]"):
        loss({**batch, "poses": batch["poses"][:, :2]})
    with pytest.raises(DataError, match=r"batch\['images'\]"):
        loss({**batch, "images": batch["images"][0]})


def test_dataclass_batch_and_detached_parts() -> None:
    @dataclasses.dataclass
    class Batch:
        images: torch.Tensor
        depth: torch.Tensor
        poses: torch.Tensor
        intrinsics: torch.Tensor
        conf: torch.Tensor | None = None

    raw = plane_batch()
    depth = raw["depth"].clone().requires_grad_(True)
    out = GPALoss()(
        Batch(raw["images"], depth, raw["poses"], raw["intrinsics"], conf=torch.ones_like(depth) * 1.5)
    )
    out.total.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all()
    assert all(not v.requires_grad and v.dim() == 0 for v in out.parts.values())
    for key in (
        "valid_fraction",
        "automask_fraction",
        "winner_gap_mean",
        "winner_gap/1",
        "conf_active",
        "cycle_active",
    ):
        assert key in out.parts
    assert out.parts["conf_active"].item() == 1.0 and out.parts["cycle_active"].item() == 0.0
    assert out.maps["loss"].shape == (1, 3, 16, 24)
