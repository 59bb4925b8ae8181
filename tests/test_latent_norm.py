"""Latent normalisation: one shared bound (the original) or per-dimension min/max."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from ldp_data.episode import Episode
from ldp_data.recipes import Recipe
from ldp_data.samplers import ObsLayout, compute_stats
from ldp_data.store import Store


def test_per_dim_latents_fill_the_unit_range(tmp_path: Path) -> None:
    path = tmp_path / "s.zarr"
    rng = np.random.default_rng(0)
    with Store.create(path) as st, st.operation("test"):
        for i in range(3):
            st.append_episode(Episode(streams={"obs/pos": rng.normal(size=(6, 2)).astype(np.float32),
                                               "action": rng.uniform(-1, 1, (6, 2)).astype(np.float32)},
                                      source_kind="test", source_uri="t", source_key=f"e{i}", optimal=True))
        # latent dim 0 spans [-4, 4], dim 1 only [0.1, 0.3]: a shared bound squeezes dim 1
        blocks = [(r.start, np.stack([np.linspace(-4, 4, r.length), np.linspace(0.1, 0.3, r.length)], 1)
                   .astype(np.float32)) for r in st.episodes()]
        st.write_derived_stream("latent/x", [2], "float32", {"vae_checkpoint": "t"}, blocks)
    layout = ObsLayout(latent_key="latent/x", proprio_keys=["obs/pos"])
    with Store.open(path) as st:
        shared = compute_stats(st, layout, [0, 1, 2], [0, 1, 2], widen=0.0)
        per_dim = compute_stats(st, layout, [0, 1, 2], [0, 1, 2], widen=0.0, latent_per_dim=True)
    np.testing.assert_allclose(shared.obs_min[:2], [-4, -4])
    np.testing.assert_allclose(shared.obs_max[:2], [4, 4])
    np.testing.assert_allclose(per_dim.obs_min[:2], [-4, 0.1], rtol=1e-6)
    np.testing.assert_allclose(per_dim.obs_max[:2], [4, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(shared.obs_min[2:], per_dim.obs_min[2:])  # proprio untouched
    with pytest.raises(ValidationError, match="latent_bound is a shared bound"):
        Recipe.model_validate({"name": "t", "store": "s", "normalization": {"latent": "per_dim", "latent_bound": 3.0}})
