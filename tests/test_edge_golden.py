"""End-to-end parity with the reference NeuralBlox (../shared/golden): the Edge map built from the
golden frames' sampled world points holds the reference latent sums, counts and decoded logits."""

import numpy as np
import pytest

from nbx_edge import Edge, EdgeConfig
from nbx_edge import geometry as G
from nbx_edge.neural_map import LOGIT_SCALE


@pytest.fixture(scope="module")
def golden_edge(golden, golden_models_dir):
    z = golden
    cfg = EdgeConfig(T_net_map=np.eye(4), lattice_origin_net_m=tuple(float(v) for v in z["scene_lb"]),
                     model_precision="fp32",  # golden points are already in the (y-up) network frame
                     latent_unobserved_weight=1.0,      # the reference fuses with the plain mean
                     accumulate_below_threshold=False,  # ... and encodes only from a frame's own points
                     measured_nodes_occupied=False)     # ... and its occupancy is the net's alone
    edge = Edge(cfg, models=golden_models_dir)
    encoded = []
    for K in range(3):
        r = edge.integrate_points(z[f"f{K}_points_world"], z[f"f{K}_c_to_w"][:3, 3].astype(np.float64))
        encoded.append(r["voxels_encoded"])
    edge.flush()
    return edge, encoded


def _crop_keys(z):
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in z["axis_n_crop"]], indexing="ij"), -1).reshape(-1, 3)
    return G.pack_keys(ijk)  # flat order i = ix*ny*nz + iy*nz + iz, as the reference


def test_counts_and_encoded_crops(golden, golden_edge):
    z = golden
    edge, encoded = golden_edge
    assert encoded == [len(z[f"f{K}_encoded_crops"]) for K in range(3)]
    slots = edge.map.slots_of(_crop_keys(z))
    dense = np.where(slots >= 0, edge.map.dense[np.maximum(slots, 0)], -1)
    count = np.where(dense >= 0, edge.map.count[np.maximum(dense, 0)], 0)
    assert np.array_equal(count, z["count_after_3_frames"])
    assert edge.map.n_dense == len(z["decoded_crops_after_3_frames"])


@pytest.mark.parametrize("j", [0, 1, 2])
def test_latent_sum_and_decoded_logits(golden, golden_edge, j):
    z = golden
    edge, _ = golden_edge
    s = edge.map.slots_of(_crop_keys(z)[[int(z[f"c{j}_crop_index"])]])[0]
    d = edge.map.dense[s]
    assert edge.map.count[d] == z[f"c{j}_count"]
    assert np.abs(edge.map.latent_sum[d] - z[f"c{j}_latent_sum"]).max() < 1e-4
    logits = edge.map.logits[d].astype(np.float64).ravel() / LOGIT_SCALE  # [kx,ky,kz] = np.mgrid order
    ref = z[f"c{j}_logits_grid"].astype(np.float64)
    assert np.abs(logits - ref).max() < 1e-3
    assert np.all(logits >= ref - 1e-5)  # stored rounded towards occupied
    # arbitrary query points through the exact path (decode_points), inside the query volume
    q = z[f"c{j}_rand_query"][:256]
    assert np.abs(edge.decode_points(q) - z[f"c{j}_rand_logits"][:256]).max() < 1e-4
    # the occupancy query returns the decoded node nearest to a point
    nodes = z[f"c{j}_query_grid"][::97].astype(np.float64)
    prob, st = edge.occupancy(nodes)
    p_ref = 1 / (1 + np.exp(-ref[::97]))
    assert np.abs(prob - p_ref).max() < 1e-3
    occ_ref = ref[::97] >= np.log(0.05 / 0.95)
    assert np.all(st[occ_ref] == 2)  # never free where the reference is occupied
    extra = (st == 2) & ~occ_ref  # conservative rounding only flips nodes at the threshold
    assert np.all(np.abs(ref[::97][extra] - np.log(0.05 / 0.95)) < 1e-3)
