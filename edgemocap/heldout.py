"""CMU motions held out of forest training, so accuracy figures come from unseen motions, and
the names of the evaluation's other choices (light to import: the command line lists them).

The pose database keeps them (the product should know every motion); evaluations drop the
motion under test from the database at run time (leave-one-out, as in the paper's Fig. 8).
"""

# what the tracker is fed (`edgemocap.evaluation.run_motion`): the forest's output, the true
# part labels (a perfect forest) or the true marker points (perfect markers)
FEEDS = ("forest", "labels", "anchors")
# the build the tracker's body model assumes: its own estimated while tracking, its own kept,
# what calibration measures on a T-pose of the performer, the rendered one
BUILDS = ("default", "fixed", "calibrated", "true")

HELD_OUT_MOTIONS = (
    "cmu/02/02_01.amc",  # walk (also the bundled demo motion)
    "cmu/16/16_16.amc",  # walk
    "cmu/02/02_03.amc",  # run/jog
    "cmu/16/16_08.amc",  # run/jog, sudden stop
    "cmu/135/135_04.amc",  # front kick
    "cmu/16/16_02.amc",  # jump
    "cmu/05/05_02.amc",  # dance, expressive arms
)

# Parameters (mean-shift bandwidths, stickiness, solver weights) are chosen on these, so the
# held-out figures stay unbiased. They are in the forest's training set, which flatters the
# labels a little; the choice of one parameter against another is what they are for.
TUNING_MOTIONS = (
    "cmu/02/02_02.amc",  # walk
    "cmu/16/16_32.amc",  # walk
    "cmu/127/127_04.amc",  # walk to run
    "cmu/127/127_19.amc",  # run, quick stop
    "cmu/135/135_07.amc",  # kick (mawashigeri)
    "cmu/49/49_02.amc",  # jump, hop on one foot
    "cmu/05/05_04.amc",  # dance
)

# A second tuning set (added after the first proved too small to tell changes of 0.2 deg /
# 0.5 mm apart: one kick moved its mean by several mm). Also in the forest's training set.
# Checked on it: floor contacts 52.8 -> 51.1 mm (a gain on both sets); the sole-point drop
# and the tracked marker-offset table were ties.
TUNING_MOTIONS_2 = (
    "cmu/03/03_01.amc",  # walk (subject 03)
    "cmu/127/127_31.amc",  # run
    "cmu/16/16_03.amc",  # jump
    "cmu/135/135_11.amc",  # kick
    "cmu/05/05_12.amc",  # dance
    "cmu/49/49_19.amc",  # exercise
    "cmu/16/16_14.amc",  # walk
)
