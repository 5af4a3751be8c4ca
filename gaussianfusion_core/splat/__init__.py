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
  (differentiable), front-to-back alpha and the method's normalised-weight mode;
- ``renders``: a flight's views in every colouring, the contact sheet, the orthophoto score;
- ``frames``: the real cameras of a COLMAP model (georeferenced like the flight's cloud) and its
  images, undistorted to pinhole frames;
- ``optimise``: splats fitted to posed frames (3DGS: Adam, L1 + D-SSIM, densification and
  pruning), RGB or °C, and scored on frames held out;
- ``files``: reading and writing either format, and PNGs of renders.
"""
