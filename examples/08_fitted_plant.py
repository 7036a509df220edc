"""08 — A cup like the paper's: the tilt on the plant fitted to the real calibration.

What: the plant's cup is not the analytic law of the other stories but the strain energy fitted
to the paper's 1357 real deformation–wrench pairs (``data/plant_cup``, docs/plant.md §3b), with
its own seal.  Its force curve has the real cup's shape: a stiff zone around its rest
compression (≈ 9 mm) and a soft plateau beyond ≈ 11 mm.  The controller knows none of it: it
learns its cup model and its seal from its own self-supervised collection on that plant
(``data/cup_dataset``: 10⁴ kept samples and the 4339 attempts whose seal slipped), as
a controller on hardware would.

Why: across the fitted cup's knee the paper's stiffness (the SPD fit of the query's neighbours
in wrench space) is 0.5–0.7 of the cup's tangent, and a one-step force correction with that
gain overshoots; taking K from the neighbours nearest the predicted deformation
(``stiffness_from="deformation"``) gives the tangent.  This story tilts the wooden cube with
that option.

What to look at: the plant law's pure-compression force curve and its stiffness at the knee
and on the plateau (about 16× apart), the seal the
controller identified beside the plant's own (printed for comparison; the controller never
reads it), and the final angle beside the estimate.

Run: ``python examples/08_fitted_plant.py [OUT_DIR]`` (OUT_DIR unused: nothing is written).
"""

import jax
import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.experiments.config import controller_dataset, identified_seal
from cupjax.sim import cup_law
from cupjax.sim.scene import plant_seal

cupjax.configure()

# 1. the plant's cup law: the wrench on the object under pure compression (X = (0, 0, p_z, 0, 0, 0))
law = cup_law.plant_cup_params("fitted")
pz_mm = np.array([-6.0, -8.0, -10.0, -12.0, -14.0, -18.0])
X = jnp.zeros((len(pz_mm), 6)).at[:, 2].set(pz_mm * 1e-3)
fz = np.asarray(jax.vmap(lambda x: cup_law.object_wrench(law, x))(X))[:, 2]
print("fitted law, pure compression, the cup's push on the object (N): "
      + ", ".join(f"{p:.0f} mm → {f:+.2f}" for p, f in zip(pz_mm, fz)))
knee = (fz[2] - fz[1]) / 2.0  # N/mm between 8 and 10 mm
plateau = (fz[5] - fz[4]) / 4.0  # N/mm between 14 and 18 mm
print(f"stiffness: {knee:.2f} N/mm at the knee (8–10 mm), {plateau:.2f} N/mm on the plateau (14–18 mm)")

# 2. what the controller learned: its seal, identified from its own collection's kept and slipped samples
cfg = cupjax.TiltConfig(goal_deg=30.0, plant_cup="fitted", stiffness_from="deformation")
ring = identified_seal("ring", dataset=controller_dataset(cfg))
true = plant_seal(law)  # the plant's truth, printed for comparison only
print(f"identified ring: mu {float(ring.seal.mu):.3f}, V {float(ring.seal.vacuum_force):.2f} N, "
      f"kappa {float(ring.seal.kappa):.3f} N, sigma {ring.sigma:.3f} N "
      f"(plant's own: mu {float(true.mu):.3f}, V {float(true.vacuum_force):.2f} N, kappa {float(true.kappa):.3f} N)")

# 3. the tilt: the wooden cube to 30° on that plant
s = cupjax.run_tilt(cfg).summary()
print(f"final angle (plant truth): {s['final_angle_deg']:.2f} deg; estimated {s['estimated_final_angle_deg']:.2f} deg")
print(f"max |estimation error|: {s['max_abs_estimation_error_deg']:.2f} deg; seal lost: {s['seal_lost']}; "
      f"QP failures: {s['qp_failures']}")
