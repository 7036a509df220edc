"""Seal constraints: closed-form margins, signs, jit/vmap/grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import seal

RING = seal.RingSeal(mu=0.6, vacuum_force=12.0, radius=0.01245, kappa=4.0, length_scale=0.01245)


def test_box_margin_closed_form():
    box = seal.PAPER_BOX  # ℓ = 0.01 m
    assert float(seal.margin(box, jnp.zeros(6))) == pytest.approx(min(4.5, 10.0, 5.4, 5.6, 2.8))
    w = jnp.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert float(seal.margin(box, w)) == pytest.approx(0.5)
    w = jnp.array([0.0, 0.0, -10.5, 0.0, 0.0, 0.0])  # pulling beyond the lower bound
    assert float(seal.margin(box, w)) == pytest.approx(-0.5)
    w = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.03])  # torsion 2 mN·m beyond 0.028 → -0.2 N at ℓ=1 cm
    assert float(seal.margin(box, w)) == pytest.approx(-0.2)
    A, b = seal.constraints(box)
    assert A.shape == (12, 6) and b.shape == (12,)


def test_ring_margin_closed_form():
    mu, V, r, k = 0.6, 12.0, 0.01245, 4.0
    ell = r
    # pure shear f_x: face √3 f_x − μ f_z ≤ μ V, normal (√3, 0, −μ) in (f, τ/ℓ) space
    fx = 2.0
    expect = (mu * V - np.sqrt(3) * fx) / np.hypot(np.sqrt(3), mu)
    faces = np.asarray(seal.face_margins(RING, jnp.array([fx, 0, 0, 0, 0, 0.0])))
    assert faces[0] == pytest.approx(expect)
    # bending: √2 τ_x ≤ π r κ, scaled: √2 ℓ τ̂ → distance (π r κ − √2 τ_x)/(√2 ℓ)
    tx = 0.05
    faces = np.asarray(seal.face_margins(RING, jnp.array([0, 0, 0, tx, 0, 0.0])))
    assert faces[6] == pytest.approx((np.pi * r * k - np.sqrt(2) * tx) / (np.sqrt(2) * ell))
    # torsion: √3 τ_z − r μ f_z ≤ r μ V, scaled normal (0,0,−rμ, 0,0, √3 ℓ)
    tz = 0.01
    faces = np.asarray(seal.face_margins(RING, jnp.array([0, 0, 0, 0, 0, tz])))
    assert faces[4] == pytest.approx((r * mu * V - np.sqrt(3) * tz) / np.hypot(r * mu, np.sqrt(3) * ell))
    # pull: f_pull = −f_z ≤ V
    faces = np.asarray(seal.face_margins(RING, jnp.array([0, 0, -13.0, 0, 0, 0])))
    assert faces[10] == pytest.approx(-1.0)


def test_ring_signs_push_helps_pull_hurts():
    shear = jnp.array([4.0, 0, 0, 0, 0, 0])
    m0 = float(seal.margin(RING, shear))
    m_push = float(seal.margin(RING, shear.at[2].set(+3.0)))  # pushing into the object
    m_pull = float(seal.margin(RING, shear.at[2].set(-3.0)))  # pulling it off
    assert m_push > m0 > m_pull
    # the boundary of the shear face: √3 f_x = μ (V + f_z)
    fz = 2.0
    fx = 0.6 * (12.0 + fz) / np.sqrt(3)
    assert float(seal.face_margins(RING, jnp.array([fx, 0, fz, 0, 0, 0]))[0]) == pytest.approx(0.0, abs=1e-12)
    # symmetric in the sign of shear, bending and torsion
    for i in (0, 1, 3, 4, 5):
        w = jnp.zeros(6).at[i].set(0.01 if i >= 3 else 1.0)
        assert float(seal.margin(RING, w)) == pytest.approx(float(seal.margin(RING, -w)))


def test_margin_is_a_distance_inside():
    # a point inside: moving by the margin along the nearest face's normal lands on the face
    box = seal.PAPER_BOX
    A, b = seal.constraints(box)
    w = jnp.array([1.0, -2.0, 3.0, 0.01, 0.02, -0.005])
    m = float(seal.margin(box, w))
    i = int(jnp.argmin(seal.face_margins(box, w)))
    s = jnp.array([1, 1, 1, 0.01, 0.01, 0.01])
    n_scaled = A[i] * s  # unit normal in (f, τ/ℓ)
    assert float(jnp.linalg.norm(n_scaled)) == pytest.approx(1.0)
    w_face = w + m * n_scaled * s  # back to (f, τ)
    assert float(seal.face_margins(box, w_face)[i]) == pytest.approx(0.0, abs=1e-12)


def test_jit_vmap_grad():
    ws = jax.random.normal(jax.random.PRNGKey(0), (7, 6)) * jnp.array([1, 1, 1, 0.01, 0.01, 0.01])
    batched = jax.jit(jax.vmap(seal.margin, in_axes=(None, 0)))(RING, ws)
    loop = np.array([float(seal.margin(RING, w)) for w in ws])
    np.testing.assert_allclose(batched, loop, rtol=1e-12)
    # gradient w.r.t. the params (traced pytree leaves) and the wrench, against finite differences
    w = jnp.array([2.0, 0.5, 1.0, 0.01, 0.0, 0.001])
    g = jax.grad(lambda p: seal.margin(p, w))(RING)
    h = 1e-6
    fd = (seal.margin(seal.RingSeal(0.6 + h, 12.0, 0.01245, 4.0, 0.01245), w)
          - seal.margin(seal.RingSeal(0.6 - h, 12.0, 0.01245, 4.0, 0.01245), w)) / (2 * h)
    assert float(g.mu) == pytest.approx(float(fd), rel=1e-6)
    gw = jax.grad(lambda x: seal.margin(RING, x))(w)
    A, _ = seal.constraints(RING)
    i = int(jnp.argmin(seal.face_margins(RING, w)))
    np.testing.assert_allclose(gw, -A[i], rtol=1e-12)  # d margin / dλ = −(active face normal)
    # batched params under vmap
    rings = seal.RingSeal(mu=jnp.array([0.5, 0.7]), vacuum_force=jnp.array([12.0, 12.0]),
                          radius=jnp.array([0.01245, 0.01245]), kappa=jnp.array([4.0, 4.0]),
                          length_scale=jnp.array([0.01245, 0.01245]))
    m = jax.vmap(seal.margin, in_axes=(0, None))(rings, jnp.array([3.0, 0, 0, 0, 0, 0]))
    assert m[0] < m[1]


def test_bad_params_type():
    with pytest.raises(TypeError, match="BoxSeal or RingSeal"):
        seal.constraints(object())
