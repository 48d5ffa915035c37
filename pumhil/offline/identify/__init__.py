"""Identification of the stage's model from a run through the loop (``pumhil identify``).

``excitation``: the multisine and what the nominal model predicts of it; ``spec``: the
experiment file, validated, and the checks before anything moves; ``fit``: eq (1) with Coulomb
friction and dead zone by equation error on smoothed signals; ``validate``: held-out variance
explained, the measured frequency response; ``model``: the result in the stage file's format.
Pure computation on arrays: the runs themselves are pumhil.ops.identify's.
"""
