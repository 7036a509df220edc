"""The pure core: jit/vmap/grad-able JAX on pytrees, importing no shell and no file format.

Spatial maths (``spatial``), seal constraints (``seal``), point contacts (``contacts``), the task
(``task``) and its kinematics (``system``), tilt plans (``plan``), the cup model and its
dataset pytree (``cup``), the QP container (``qp``) and its backends (``qp_backends``), the
estimation and control QPs (``estimate``, ``control``) and the controller, made of small parts
(``controller_params``, ``observer``, ``preload``, ``modes``) composed by ``controller``.
See ``docs/architecture.md``.
"""
