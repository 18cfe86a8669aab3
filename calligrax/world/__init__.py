"""The simulated writing cell: the xArm7 scene, mink IK, the servo, the ink, ray-cast camera images,
perturbations, the C MuJoCo cell and the batched MJX engine."""
