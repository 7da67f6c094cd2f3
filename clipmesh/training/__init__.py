"""Training the models the engine uses, as opposed to using them (``clipmesh.guidance``).

- ``prior``: our own diffusion prior (text embedding -> CLIP image embedding) on paired,
  memory-mapped CLIP embeddings: ``python -m clipmesh.training prior --text-emb T.npy
  --image-emb I.npy --out DIR`` writes ``DIR/prior.pt``, loadable with
  ``DiffusionPrior.from_checkpoint``.
- ``offline_clip`` (with its training data, ``offline_renders``): the shipped shapes-and-colours
  CLIP models (``clipmesh.guidance.shipped``); ``tools/train_offline_model.py`` is its command.

Nothing is imported here: each submodule pulls in torch when it is imported.
"""
