"""One contacts service: all contacts of a state, rattlers, and a grain touching its own image."""
from __future__ import annotations

import numpy as np
import pytest

from granular import registry
from granular.analyses.base import AnalysisInput
from granular.analyses.basic import ContactAnalysis, StressAnalysis
from granular.contacts import RattlerResult, default_min_contacts, rattlers, state_contacts
from granular.kernels.rotation import random_quaternions
from granular.potentials.base import Contacts
from granular.state import State

BROAD = ("brute-force", "cell-list", "fcl")


def ring_in_thin_cell() -> State:
    """Three unit spheres on a ring along x (spacing 0.95) in a cell 0.9 thick in z.

    Each sphere touches its two ring neighbours and its own images at ±0.9 ẑ (a cell
    thinner than a grain): 3 ring contacts and 3 self-image contacts, Z = 4 for everyone.
    """
    sph = registry.create("shapes", {"kind": "sphere", "diameter": 1.0})
    h = np.diag([2.85, 3.0, 0.9])
    frac = np.array([[0.0, 0.5, 0.5], [1 / 3, 0.5, 0.5], [2 / 3, 0.5, 0.5]])
    return State(h, frac, None, np.zeros(3, dtype=int), [sph])


def _evaluator(state, kind="harmonic"):
    return registry.create("potentials", {"kind": kind}).bind(state.shapes, state.species)


def _key(c: Contacts):
    return sorted((int(a), int(b), tuple(np.rint(s).astype(int))) for a, b, s in zip(c.i, c.j, c.shift))


def test_self_image_contacts_are_found_by_every_broad_phase():
    st = ring_in_thin_cell()
    ev = _evaluator(st)
    got = {bp: state_contacts(st, ev, registry.create("broadphases", {"kind": bp})) for bp in BROAD}
    default = state_contacts(st, ev)
    for bp, c in got.items():
        assert _key(c) == _key(default), bp
    c = default
    assert len(c) == 6
    self_image = c.i == c.j
    assert int(self_image.sum()) == 3
    assert np.all(np.abs(c.shift[self_image][:, 2]) == 1) and np.all(c.shift[self_image][:, :2] == 0)
    # depth σ − r: 1 − 0.9 against an image, 1 − 0.95 against a ring neighbour
    np.testing.assert_allclose(c.overlap, np.where(self_image, 0.1, 0.05), rtol=1e-12)
    assert c.mean_depth() == float(np.mean(c.overlap))


def test_a_grain_touching_its_own_image_counts_both_images():
    """The summary's and the analysis's rattler counts agree in a cell thinner than a grain.

    Before: the contact analysis dropped i == j contacts from its rattler test (every
    grain of this ring a rattler, Z_nonrattler = 0) while the stage summary kept them
    (no rattler, Z = 4)."""
    st = ring_in_thin_cell()
    ev = _evaluator(st)
    c = state_contacts(st, ev)
    r = rattlers(st.n_grains, c, default_min_contacts(st))
    assert isinstance(r, RattlerResult)
    assert default_min_contacts(st) == 4
    assert r.n_rattlers == 0 and r.alive.all()
    np.testing.assert_array_equal(r.z, [4, 4, 4])
    assert r.contact_number == 4.0 == r.contact_number_all == 2 * len(c) / st.n_grains
    out = ContactAnalysis().compute(AnalysisInput(st, ev, 1e-3, np.zeros((3, 3))))
    assert out["n_rattlers"] == r.n_rattlers == 0
    assert out["contact_number_nonrattler"] == r.contact_number == 4.0
    assert out["contact_number"] == r.contact_number_all
    assert out["n_contacts"] == len(c) == 6
    assert out["rattler_fraction"] == 0.0
    # a stricter threshold makes them all rattlers, the same way in both
    r5 = rattlers(st.n_grains, c, 5)
    out5 = ContactAnalysis(min_contacts=5).compute(AnalysisInput(st, ev, 1e-3, np.zeros((3, 3))))
    assert r5.n_rattlers == out5["n_rattlers"] == 3 and r5.contact_number == 0.0
    np.testing.assert_array_equal(r5.z, 0)


def test_rattler_removal_is_iterative():
    # a chain 0-1-2-3 plus a tetrahedral cluster 4..7 (each with 3 others) and 8 touching 4..7:
    # with z_min = 4, 0..3 go first, then nothing else changes.
    edges = [(0, 1), (1, 2), (2, 3), (3, 4)]
    cluster = [4, 5, 6, 7, 8]
    edges += [(a, b) for k, a in enumerate(cluster) for b in cluster[k + 1:]]
    i = np.array([e[0] for e in edges])
    j = np.array([e[1] for e in edges])
    c = Contacts(i, j, np.zeros((len(i), 3)), np.zeros((len(i), 3)), np.zeros((len(i), 3)), np.ones(len(i)))
    r = rattlers(9, c, 4)
    np.testing.assert_array_equal(r.alive, [False] * 4 + [True] * 5)
    np.testing.assert_array_equal(r.z, [0] * 4 + [4] * 5)
    assert r.n_rattlers == 4 and r.contact_number == 4.0
    np.testing.assert_array_equal(r.z_all, [1, 2, 2, 2, 5, 4, 4, 4, 4])
    with pytest.raises(ValueError):
        r.alive[0] = True  # results are read-only


def test_analysis_contacts_come_from_the_service():
    rng = np.random.default_rng(3)
    shape = registry.create("shapes", {"kind": "cube"})
    n = 10
    L = (n * shape.volume / 0.5) ** (1 / 3)
    st = State(np.eye(3) * L, rng.random((n, 3)), random_quaternions(rng, n), np.zeros(n, dtype=int), [shape])
    pot = registry.create("potentials", {"kind": "overlap-volume"})
    ev = pot.bind(st.shapes, st.species)
    c = state_contacts(st, ev)
    assert len(c) > 3
    # an unbound potential is bound on use and gives the same contacts
    assert _key(state_contacts(st, pot)) == _key(c)
    s_bound = StressAnalysis().compute(AnalysisInput(st, ev, 1e-3, np.zeros((3, 3))))
    s_unbound = StressAnalysis().compute(AnalysisInput(st, pot, 1e-3, np.zeros((3, 3))))
    np.testing.assert_array_equal(s_bound["stress"], s_unbound["stress"])
    np.testing.assert_allclose(s_bound["stress"], np.einsum("ki,kj->ij", c.force, c.branch) / st.volume,
                               rtol=1e-13)
    assert c.mean_depth() == pytest.approx(float(np.mean(c.depth)), rel=0, abs=0)
    r = rattlers(n, c, default_min_contacts(st))
    out = ContactAnalysis().compute(AnalysisInput(st, ev, 1e-3, np.zeros((3, 3))))
    assert default_min_contacts(st) == 7
    assert out["n_rattlers"] == r.n_rattlers and out["contact_number_nonrattler"] == r.contact_number
    # an evaluator bound for another scene is refused
    with pytest.raises(ValueError):
        state_contacts(st, pot.bind(st.shapes, np.zeros(n + 1, dtype=int)))
