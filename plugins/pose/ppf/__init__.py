"""Point-pair-feature voting (Drost et al., CVPR 2010) in torch, for CPU and CUDA.

model.py builds the model description (sampled points, quantised pair
features in a CSR table, model-side alpha angles, closest-point grids for
ICP); scene.py turns a depth image into points with normals; neighbours.py
finds pairs within a radius (voxel hash) and nearest model samples (grids);
voting.py casts the votes and reads the peaks; clustering.py groups the
poses (symmetry-aware); refine.py runs the batched point-to-plane ICP and
scores the hypotheses against the depth image. estimator.py wraps it all as
the ``ppf-full`` and ``ppf-masked`` plugins; profile.py times every stage
(``python -m posekit.plugins.pose.ppf.profile``).
"""
