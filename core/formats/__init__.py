"""The contracts shared with tools and tests outside the code (DESIGN.md, "Contracts").

:mod:`.result` is the result JSON (``reebrig-kinematics``), :mod:`.ground_truth` the
``ground_truth.json`` of synthetic captures (``reebrig-ground-truth``): the synthetic captures
write the second, the scoring reads both.
"""
