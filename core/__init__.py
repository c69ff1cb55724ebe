"""What curation and training share: the workspace and its views, samples, the reward, the stage
plan, run configs, errors, shared CLI options, the expression vocabulary, and ``models/`` (family
adapters, the backend protocol and its engines, sampling, the embedded checkpoints).

Layers point one way: ``data_schemas`` <- ``core`` <- {``curate``, ``train``} <- ``pipelines`` <-
``bench``. Nothing here imports a curation stage or the trainer.
"""
