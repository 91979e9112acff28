"""High-fidelity refinement (HFR) of coarse crack masks, one small stage per module.

seeds -> windows -> membership -> morphology (dilate, erode) -> watershed; ``refine``
strings them together. Parameters live in one dataclass per stage, gathered in
:class:`vision.hfr.refine.HfrConfig`.
"""
