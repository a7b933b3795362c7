"""Actor calibration from a T-pose (method.md, "Actor calibration").

skeleton_prior: PCA over CMU bone lengths, s = s_mean + H tau.
cylinders: RANSAC cylinder per body part on the first frame -> initial lengths s0, limb radii.
fit: refinement of bone lengths s and marker offsets v over 10 T-pose frames; the actor file.
tpose: deciding that the performer holds a T-pose.
"""
