"""The human template and naming (the paper's assumption of sec. 2.2, made explicit).

The paper assumes a body with five end points and two or three branch points; these modules
give the found joints their roles (:mod:`.naming`: head, arms, legs, left and right, completed
from Winter's segment proportions where motion shows no joint), and place the joints that the
motion never shows from the body's shape: the trunk on the axial path through the neck's waist
(:mod:`.axial`), the limb roots (:mod:`.limbs`: hips on the thigh's axis, shoulders where the
arm's path meets the clavicles' sphere).
"""
