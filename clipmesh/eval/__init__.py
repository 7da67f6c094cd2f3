"""The paper's evaluation: ``python -m clipmesh.eval run`` generates the shapes of a caption
file (the 153 object-centric COCO captions by default; ``--ablation`` for Table 2's rows), and
``python -m clipmesh.eval score`` computes their CLIP R-precision (Table 1). See
docs/EVALUATION.md.

Modules: ``captions`` (caption files, package data), ``paper`` (the paper's figures and
ablation rows), ``run`` (work units, shards, generation), ``score`` (the metric, held-out
renders, tables). Importing this package imports nothing heavy.
"""
