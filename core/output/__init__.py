"""What a run hands on: the BVH writer (:mod:`.bvh_export`), skinning weights of the rest
mesh (:mod:`.skinning`) and the paper's scoring against ground truth (sec. 3.1, Eq. 7-9,
:mod:`.evaluate`)."""
