"""EdgeConfig: defaults = the paper's CPU configuration, validation, YAML round trip, frames."""

import numpy as np
import pytest

from nbx_edge import frames
from nbx_edge.config import ConfigError, EdgeConfig, dump_config


def test_defaults_are_the_cpu_configuration():
    c = EdgeConfig()
    assert (c.voxel_size_m, c.input_size_m, c.queries_per_axis) == (1.0, 1.2, 25)
    assert c.query_size_m == 1.0 and not c.boundary_interpolation
    assert (c.sampling_ratio, c.voxel_update_threshold, c.depth_max_m) == (0.05, 0.05, 3.0)
    assert c.query_spacing_m == pytest.approx(0.04)


def test_network_from_map_default_and_override():
    assert np.array_equal(EdgeConfig().network_from_map, frames.network_from_map("ned"))
    assert np.array_equal(EdgeConfig(map_frame="enu").network_from_map, frames.network_from_map("enu"))
    # NED north (x) maps to network -z, down (z) to -y (y-up network frame)
    T = EdgeConfig().network_from_map
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 0, -1]) and np.allclose(T[:3, :3] @ [0, 0, 1], [0, -1, 0])
    A = np.array([[0.842452397, -0.309026227, 0.44133519, 0.0], [0.0, -0.819152044, -0.573576436, 2.7],
                  [0.538770785, 0.483210844, -0.690096603, 0.0], [0, 0, 0, 1]])
    c = EdgeConfig(T_net_map=A)
    assert np.allclose(c.network_from_map, A) and np.allclose(c.map_from_network @ A, np.eye(4), atol=1e-6)


def test_paper_other_settings_and_boundary_interpolation():
    c = EdgeConfig(voxel_size_m=0.5, input_size_m=0.7, queries_per_axis=16, boundary_interpolation=True)
    assert c.query_size_m == pytest.approx(0.6)
    assert c.query_spacing_m == pytest.approx(0.5 / 16)


@pytest.mark.parametrize("kw, word", [
    ({"voxel_size_m": -1.0}, "voxel_size_m"), ({"input_size_m": 0.5}, "input_size_m"),
    ({"queries_per_axis": 1}, "queries_per_axis"), ({"queries_per_axis": 2.5}, "queries_per_axis"),
    ({"depth_max_m": 0.0}, "depth_max_m"), ({"sampling_ratio": 1.5}, "sampling_ratio"),
    ({"tau_occ": 1.0}, "tau_occ"), ({"map_frame": "nwu"}, "map_frame"),
    ({"T_net_map": np.diag([1.0, 1.0, -1.0, 1.0])}, "T_net_map"), ({"model_precision": "fp16"}, "model_precision"),
    ({"lattice_origin_net_m": (0, 0)}, "lattice_origin_net_m"), ({"boundary_interpolation": "yes"}, "boundary"),
    ({"evidence_hit_logodds": 0}, "evidence_hit_logodds"), ({"evidence_hit_logodds": True}, "evidence_hit_logodds"),
    ({"evidence_clears_net_misses": 5}, r"evidence_clears_net_misses must be an integer in \[0, 4\]"),
    ({"evidence_miss_margin_m": -0.1}, "evidence_miss_margin_m"), ({"accumulate_below_threshold": 1}, "accumulate"),
])
def test_invalid_values_are_named(kw, word):
    with pytest.raises(ConfigError, match=word):
        EdgeConfig(**kw)


def test_yaml_round_trip_and_unknown_keys(tmp_path):
    c = EdgeConfig(map_frame="enu", voxel_size_m=0.5, input_size_m=0.7, lattice_origin_net_m=(1.0, 2.0, 3.0))
    p = tmp_path / "c.yaml"
    p.write_text(c.to_yaml())
    assert EdgeConfig.from_yaml(p) == c
    assert EdgeConfig.from_yaml(dump_config()) == EdgeConfig()
    p.write_text("voxel_size: 1.0\n")
    with pytest.raises(ConfigError, match="voxel_size"):
        EdgeConfig.from_yaml(p)
    p.write_text("voxel_size_m: 1\ninput_size_m: 2\n")  # ints are accepted for metres
    assert EdgeConfig.from_yaml(p).input_size_m == 2.0
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        EdgeConfig.from_yaml(p)


def test_dump_config_cli(tmp_path):
    from typer.testing import CliRunner

    from nbx_edge.cli import app

    r = CliRunner().invoke(app, ["dump-config"])
    assert r.exit_code == 0, r.output
    assert EdgeConfig.from_yaml(r.output) == EdgeConfig()
    bad = tmp_path / "bad.yaml"
    bad.write_text("depth_max_m: -3\n")
    r = CliRunner().invoke(app, ["dump-config", "--config", str(bad)])
    assert r.exit_code != 0 and "depth_max_m" in r.output
