"""The embedded models' builds and the checks of what they see.

- ``build``: the base-model build loop (``make base-model``, ``make base-refer``).
- ``tiny``: the embedded ``tiny`` model (memorises the sample data; the tests' model).
- ``competence``: what a model sees, per split, family and held-out factor (``make competence``).
- ``probe``: does a checkpoint read the image or answer from the text alone.
"""
