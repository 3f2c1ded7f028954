"""Point-pair-feature voting (Drost et al., CVPR 2010) in torch, for CPU and CUDA.

model.py builds the model description (sampled points, quantised pair
features in a CSR table, model-side alpha angles); scene.py turns a depth
image into sampled points with normals; voting.py casts the votes and reads
the peaks; clustering.py groups the poses (symmetry-aware); refine.py runs ICP
and scores the hypotheses against the depth image. estimator.py wraps it all
as the ``ppf-full`` and ``ppf-masked`` plugins.
"""
