"""Gaussian splats: a cloud's points as anisotropic 3D Gaussians, their files, and renders of them.

Chapters, in the order the method uses them:

- ``gaussians``: the ``Splats`` model (centres relative to a float64 origin, log-scales, unit
  quaternions, opacity logits, spherical-harmonic colour, extra per-splat values) and the algebra
  every other module shares (quaternion → rotation, covariance, SH ↔ RGB);
- ``initialise``: splats from a point cloud (the method's Appendix C: PCA covariance of k = 20
  neighbours + λ I, opacity from density and confidence, colour by RGB, temperature or cluster);
- ``ply`` and ``spz``: the standard 3DGS PLY layout and Niantic's SPZ (gzip v2–3, zstd v4);
- ``camera``: pinhole and orthographic cameras, nadir and oblique views around a scene;
- ``rasterise``: EWA projection and depth-sorted compositing in torch on the CPU
  (differentiable), front-to-back alpha and the method's normalised-weight mode.
"""
