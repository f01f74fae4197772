"""Held-out error per stage (lumitexel.heldout)."""

import math

import numpy as np
import pytest

from lumitexel.brdf.lafortune import Lafortune, predict_each
from lumitexel.errors import InputError
from lumitexel.heldout import cluster_svbrdf, heldout_chain, select_stage
from lumitexel.options import ClusterOptions, NormalOptions, ProjectOptions
from lumitexel.synthetic import synthetic_lumitexels

# two materials that differ in colour as well as in lobe: a lumitexel's label is then
# determined by its diffuse samples (materials differing only in N are told apart by the
# highlight sample alone, and a held-out highlight then tests the labelling, not the fit)
MATERIALS = [
    Lafortune.modified_phong([0.30, 0.12, 0.05], [12.0]),
    Lafortune.modified_phong([0.06, 0.14, 0.32], [40.0]),
]
CL = ClusterOptions(materials=2)
PR = ProjectOptions(basis_size=2)
NF = NormalOptions(iterations=1, cluster_normals="mesh")


def _set(noise, seed=1, n=800):
    s = synthetic_lumitexels(MATERIALS, n_lumitexels=n, noise=noise, seed=seed)
    lt = s.lumitexels
    # ten "images", each sample taken in one of them (synthetic sets have no image ids)
    lt.image = np.random.default_rng(seed).integers(0, 10, lt.n_samples).astype(np.int32)
    return lt, s


def _by_stage(result, part, measure="relative_rms"):
    return {st["stage"]: st[part][measure] for st in result["stages"]}


def test_exact_data_is_predicted_on_held_out_images():
    """Noise-free samples of two known materials under the true normals: every stage from
    the cluster BRDFs on predicts held-out images as well as the fitted ones."""
    lt, _ = _set(0.0)
    r = heldout_chain(lt, CL, PR, NF)
    # P: the initial bases beside PFA's; NF0: the plain normal fit, the first step of the
    # robust (default) one
    assert [st["stage"] for st in r["stages"]] == ["1", "C", "P", "F", "NF", "NF0"]
    held = _by_stage(r, "heldout")
    # float32 samples, LM to its tolerances: 1e-3 relative is far below the 1-BRDF error
    for stage in ("C", "P", "F", "NF"):
        assert held[stage] < 2e-3, (stage, held[stage])
    assert held["1"] > 0.1  # one BRDF for two colours cannot predict either
    assert r["split"]["heldout_images"] == [int(i) for i in r["split"]["heldout_images"]]
    assert r["split"]["validation_samples"] > 0.1 * lt.n_samples


def test_noise_is_the_held_out_error_of_the_true_model():
    """Multiplicative noise U(-a, a): the relative RMS of the truth is a / sqrt(3); the
    cluster BRDFs (2 x 7 parameters for ~9000 samples) reach it on held-out images, and
    the fit's error on its own samples is not above it."""
    a = 0.1
    lt, _ = _set(a, seed=2, n=1200)
    r = heldout_chain(lt, CL, PR, NF, seed=3)
    held, fitted = _by_stage(r, "heldout"), _by_stage(r, "train")
    expect = a / math.sqrt(3.0)
    # the noise's relative RMS over ~2000 held-out samples: within 10 % of a / sqrt(3)
    assert expect * 0.9 < held["C"] < expect * 1.15, held["C"]
    assert fitted["C"] <= held["C"] * 1.02
    # the per-lumitexel stages fit ~9 samples with more freedom: their fitted error drops
    # below the noise, and the held-out error shows it (this is what the table is for)
    assert fitted["F"] < fitted["C"]
    assert held["F"] >= fitted["F"]


def test_measures_equal_an_independent_evaluation():
    """The held-out C-stage measures equal the BRDFs evaluated sample by sample in numpy
    (lumitexel.brdf.lafortune.predict_each) under labels re-derived from the cluster
    BRDFs' training errors: with two well-separated materials the clustering labels are
    the true ones, so the true labels give the same prediction."""
    from lumitexel.clustering import cluster
    from lumitexel.validation import split_samples

    lt, s = _set(0.05, seed=4, n=600)
    r = heldout_chain(lt, CL, PR, NF, normals=False, seed=5)
    split = split_samples(lt, 0.2, 5)
    clus = cluster(split.train, options=CL)
    val = split.validation
    truth = s.labels[split.validation_lumitexels]
    own = val.sample_lumitexel()
    # cluster c of the fit is the true material with the closer diffuse colour
    rho = np.array([b.rho_d for b in clus.brdfs])
    match = [int(np.argmin([np.abs(m.rho_d - r_).sum() for m in MATERIALS])) for r_ in rho]
    assert sorted(match) == [0, 1]
    got_labels = clus.labels[split.validation_in_train]
    assert np.mean(np.array(match)[got_labels] == truth) > 0.99
    params = np.stack([b.to_params() for b in clus.brdfs])[got_labels[own]]
    pred = predict_each(params, val.light, val.view, val.normal[own])
    obs = val.reflectance.astype(np.float64)
    res = pred - obs
    c = {st["stage"]: st["heldout"] for st in r["stages"]}["C"]
    assert c["rms"] == pytest.approx(math.sqrt(np.sum(res**2) / (3 * val.n_samples)), rel=1e-6)
    assert c["relative_rms"] == pytest.approx(math.sqrt(np.sum(res**2) / np.sum(obs**2)),
                                              rel=1e-6)  # fmt: skip
    assert c["relative_mae"] == pytest.approx(np.abs(res).sum() / np.abs(obs).sum(), rel=1e-6)


def test_the_initial_bases_are_scored_beside_pfas():
    """With PFA (the default) the chain scores the projection on the initial bases (P) as
    well: the same measures, bit for bit, as the P stage of a chain with PFA off (the
    same split and clustering), and without PFA there is no F."""
    lt, _ = _set(0.05, seed=7, n=600)
    on = heldout_chain(lt, CL, PR, normals=False, seed=1)
    off = heldout_chain(lt, CL, ProjectOptions(basis_size=2, pfa=False), normals=False, seed=1)
    assert [s["stage"] for s in on["stages"]] == ["1", "C", "P", "F"]
    assert [s["stage"] for s in off["stages"]] == ["1", "C", "P"]
    p_on, p_off = on["stages"][2], off["stages"][2]
    assert p_on["train"] == p_off["train"] and p_on["heldout"] == p_off["heldout"]
    assert p_on["choices"] == p_off["choices"]
    # PFA fits the bases to the training samples: its fitted error is the lower one
    assert on["stages"][3]["train"]["rms"] < p_on["train"]["rms"]


def test_deterministic_for_a_seed_and_needs_images():
    lt, _ = _set(0.05, seed=6, n=400)
    a = heldout_chain(lt, CL, PR, normals=False, seed=1)
    b = heldout_chain(lt, CL, PR, normals=False, seed=1)
    assert a["stages"] == b["stages"] and a["split"] == b["split"]
    c = heldout_chain(lt, CL, PR, normals=False, seed=2)
    assert c["split"]["heldout_images"] != a["split"]["heldout_images"]
    lt.image = None
    with pytest.raises(InputError, match="no per-sample image ids"):
        heldout_chain(lt, CL, PR, normals=False)


def test_select_stage_takes_the_lowest_held_out_error_ties_to_the_later_stage():
    def doc(errors):
        return {"stages": [{"stage": k, "heldout": {"relative_rms": v}} for k, v in errors]}

    assert select_stage(doc([("1", 0.01), ("C", 0.3), ("F", 0.2), ("NF", 0.25)]))[0] == "F"
    assert select_stage(doc([("1", 0.5), ("C", 0.3), ("F", 0.3), ("NF", 0.3)]))[0] == "NF"
    assert select_stage(doc([("1", 0.5), ("C", 0.1), ("P", 0.3)])) == ("C", {"C": 0.1, "P": 0.3})
    with pytest.raises(ValueError):
        select_stage(doc([("1", 0.5)]))
    # the plain normal fit where it predicts better; the robust one on a tie
    assert select_stage(doc([("C", 0.3), ("F", 0.2), ("NF", 0.25), ("NF0", 0.15)]))[0] == "NF0"
    assert select_stage(doc([("C", 0.3), ("F", 0.2), ("NF", 0.15), ("NF0", 0.15)]))[0] == "NF"


def test_the_plain_stage_is_the_robust_fits_first_step():
    """With the robust loss (the default) the chain also scores its first step, the plain
    normal fit (NF0): the same measures as the NF stage of a chain with robust off (the
    same split, the same plain fit), and without the robust loss there is no NF0."""
    lt, _ = _set(0.05, seed=4, n=600)
    rob = heldout_chain(lt, CL, PR, NormalOptions(iterations=1, cluster_normals="mesh",
                                                  robust="cauchy"), seed=2)  # fmt: skip
    off = heldout_chain(lt, CL, PR, NormalOptions(iterations=1, cluster_normals="mesh",
                                                  robust="off"), seed=2)  # fmt: skip
    st_rob = {s["stage"]: s for s in rob["stages"]}
    st_off = {s["stage"]: s for s in off["stages"]}
    assert "NF0" not in st_off and "NF0" in st_rob
    assert st_rob["NF0"]["train"] == st_off["NF"]["train"]
    assert st_rob["NF0"]["heldout"] == st_off["NF"]["heldout"]
    assert st_rob["F"] == st_off["F"]  # the stages before the normal fit are the same


def test_cluster_svbrdf_predicts_the_cluster_brdfs():
    from lumitexel.clustering import cluster
    from lumitexel.fitting import rms_error

    lt, _ = _set(0.05, seed=7, n=300)
    clus = cluster(lt, options=CL)
    sv = cluster_svbrdf(clus, {"C": 1.0})
    assert sv.basis_size == 1 and sv.rms == {"C": 1.0}
    assert sv.rms_error(lt) == pytest.approx(rms_error(lt, clus.brdfs, clus.labels), rel=1e-9)


def test_given_held_out_images_give_the_seeded_splits_chain():
    """``images``: the chain of a split given by its image ids is the chain of the
    seeded split that holds out the same images, measure for measure."""
    lt, _ = _set(0.05, seed=4, n=400)
    r = heldout_chain(lt, CL, PR, normals=False, seed=5)
    held = list(r["split"]["heldout_images"])
    g = heldout_chain(lt, CL, PR, normals=False, images=held[::-1])
    assert list(g["split"]["heldout_images"]) == held
    assert g["split"]["given"] and "given" not in r["split"]
    assert [st["stage"] for st in g["stages"]] == [st["stage"] for st in r["stages"]]
    for a, b in zip(g["stages"], r["stages"], strict=True):
        assert a["heldout"] == b["heldout"] and a["train"] == b["train"]
