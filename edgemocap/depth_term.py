"""The depth term: the person's depth points fitted to the body model's surface (ICP).

The 15 markers say roughly where each part's centre is. They say little about the angles
between them: a lower-leg marker is the mean of a shin and a foot (`edgemocap.markers`), so the
knee and the foot are seen through one blurred point. The depth image shows the shin itself.
The depth term adds to the solver's energy (`edgemocap.solver`, `SurfacePoints`)

    E_depth(q) = (lambda_depth / D) sum_j log(1 + (n_j . (s_j(q) - p_j))^2 / (2 sigma_d^2))

over D depth points p_j of the person (an even spread over the segmentation mask), each matched
to the point s_j of the body model's surface (`edgemocap.body.model`) where the camera's ray
through p_j enters it, at the pose the markers gave (or, with no entry near p_j, the nearest
surface point; "Along the camera's ray" below), n_j the surface normal there: point-to-plane
ICP, the point free to slide along the surface. A match is a point fixed on its bone, so
s_j(q) moves with the pose as a marker anchor does and the solver's Jacobian serves it; after a
solve the points are matched again at the new pose (`rounds`). The Lorentzian keeps a depth
point the model does not explain (a wrong segmentation, a loose sleeve) from pulling hard.
Matches farther than `max_distance_m` from the surface are left out: the markers, the prior
and the depth check (`edgemocap.depth_check`) put the body near its pixels; ICP only refines.

The body model is the actor's skeleton with the build calibration measured (`BodyModel`,
`edgemocap.calibration.build`; without an actor file, or one without radii, the model's
default build); a performer thinner or heavier than the model pulls the surface, and so the
bones, by the difference along the normals. Random builds on the tuning motions (one seed):
30.47 mm with the default build, 24.38 with the calibrated one, 24.22 with the true one.
Learning the performer's girth from the matches was tried and dropped: the points' distance
from the axes over the radii, a median over each frame's matches, read 1.03 for a performer of
the model's own build (misfit leaves the data outside the model more often than inside) and
drifted up for every build (after 120 frames 1.14 for the model's build, 1.09 for a thin one
of girth 0.85), costing 2.8 mm on the model's build.

Parameters chosen on the tuning motions (`heldout.TUNING_MOTIONS` + `_2`, 14 x 120 frames on a
treadmill, one noise seed; deg / MPJPE mm / mAP@10cm %). Without the term 6.24 / 36.64 / 94.56.
Weight 10 / 20 / 40 / 80 / 160 / 320: 5.68 / 31.53, 5.27 / 28.43, 4.96 / 26.07, 4.56 / 23.17,
4.31 / 21.61, 3.99 / 19.98 / 97.55. The renders there use the body model's own build, which
flatters the term, so the weight was chosen on the same motions with a random build per motion
(`BodyShape.random`, `edgemocap eval --random-builds`; without the term 6.58 / 40.38 / 93.13):
weight 80 / 160 / 320 / 640 / 1280: 5.20 / 34.92, 5.13 / 34.00, 4.76 / 32.38 / 96.12, 5.04 /
32.17, 5.10 / 31.93: 320. At 320, random builds: sigma 0.01 / 0.03 m: 5.22 / 34.77, 4.85 /
32.09; 300 points: 4.77 / 32.15; rounds 1 / 3: 5.23 / 35.26, 4.62 / 31.25; 5 iterations per
round: 4.80 / 31.92. Builds far from the model's, weight 80: girth 0.85 6.72 / 41.97 -> 4.84 /
26.98, girth 1.3 with a deeper torso 6.73 / 42.68 -> 5.56 / 41.10. Left out at (re)
initialisation (where a database match can leave a leg far off and the first matches lock it
there: held-out 05_02, noise seed 0, 99 -> 21 mm): tuning, one seed, treadmill 19.81 -> 20.68
mm, crossing the room 33.93 -> 35.06: kept in. That failure is the forest's: at 05_02's
first frame the left lower leg is nearly hidden (3 of the 160 points) and the forest labels 11
of the 16 points on the right lower leg left, so the model's left leg is fitted onto it; the
limb sides (`edgemocap.limb_sides`) then follow the tracked legs. Matching a point the forest
labels as one side's part only to that side (not the other side's same part) left it as it was
(98 mm) and cost the tuning motions (one seed, treadmill 19.81 -> 21.19 mm; random builds 32.38
-> 34.37): dropped. Letting the limb sides follow the tracked pose only after 5 tracked frames
from a (re)initialisation fixes 05_02 (83 -> 23 mm, with the single LM step below) but is mixed
on the tuning motions (one seed, MPJPE: treadmill 18.35 -> 18.28, turning 28.12 -> 28.79,
crossing the room 31.21 -> 34.06, back start 31.70 -> 31.37): not shipped.
While tracking with the prior, the markers' solve before the rounds takes one LM linearisation
from the last pose, not up to the solver's 10 (`markers_iterations`; IK, with no prior to hold
the pose, keeps the full solve: held out 9.33 / 42.1 mm with one step, 8.27 / 34.9 in full):
fitted to convergence the pose first drifts towards the markers' biases, and the rounds start
their matches from there. Tuning
motions, one seed, MPJPE mm, up to 10 / 2 / 1 linearisations: treadmill 19.74 / 18.90 / 18.35
(3.95 / 3.93 / 3.90 deg), random builds 32.38 / 31.36 / 30.49, turning at 90 deg/s 33.34 /
29.21 / 28.12 (5.24 / 4.92 / 4.78 deg), crossing the room 33.93 / 32.61 / 31.21, back start
31.56 / 32.55 / 31.70; and no LM step before the first match is worse (the stale matches
above).
The rounds have not converged after two: a first round moved some marker anchor by 20 mm or
more on every frame (median 24-28 mm, tuning 16_32 and 135_11), the second by 3-20 mm (median
6-12), so a stop once a round moves no anchor by more than 3 mm almost never fires (8 of 180
rounds with three; figures the same to the last digit) and a third round, better, costs a
solve (with the single LM step before, random builds 30.49 -> 29.82 mm, 4.62 -> 4.54 deg, for
about a millisecond a frame on the bench's slow box: kept at two; five since the points' cost
fell, below). The weight re-checked with
the single step (random builds): 160 / 320 / 640: 32.18 / 30.49 / 30.64 mm, 4.80 / 4.62 / 4.74
deg: 320 kept.
The number of points re-tried with the tracker of later sessions (the depth check's restarts,
the far-marker gate, the upper legs' limb sides): 160 -> 200 -> 240 points, tuning, three
seeds, deg / MPJPE mm / mAP@10cm % on a treadmill 3.81 / 17.2 / 98.3 -> 3.76 / 17.1 / 98.3 ->
3.67 / 16.6 / 98.4, crossing the room 4.92 / 28.4 / 88.8 -> 4.79 / 27.7 / 89.0 -> 4.75 / 26.8
/ 89.1, turning at 90 deg/s 4.54 / 24.8 / 96.3 -> 4.47 / 24.6 / 96.4 -> 4.40 / 23.6 / 96.6,
starting from behind 4.91 / 26.9 / 96.0 -> 4.80 / 26.6 / 96.2 -> 4.74 / 26.1 / 96.2; random
builds (the build estimated while tracking) 4.28 / 23.7 / 97.6 -> 4.18 / 22.9 / 97.8 -> 4.13 /
22.9 / 97.7 (180 points: 4.29 / 23.7 / 97.5; one seed alone had 240 worse, 24.8 -> 25.6 mm:
single random-build runs swing). The weight is spread over the points (lambda_depth / D), so
more points fit the same total pull with less sampling noise; 240 shipped first, as the
points' cost grew with them (`edgemocap bench --no-reference`, "solve" median 1.75 -> 3.82 ms
at 960 points).
Then the solver was made to take a depth point for a 6 x 6 update (`solver`,
`_depth_normal_equations`) and the match to skip far primitives (`_match_surface`), the same
poses for less (960 points: a solve 4.3x, a match 3x faster), and the points, rounds and weight
re-tried together, tuning, three seeds, in the order tried (treadmill, crossing the room,
turning, back start, random builds):
  points 320: 3.55 / 16.2 / 98.4, 4.62 / 26.6 / 89.2, 4.25 / 23.2 / 96.6, 4.63 / 26.1 / 96.2,
    4.03 / 22.2 / 97.9; 400: 3.56 / 15.9, 4.56 / 26.2, 4.20 / 22.9, 4.56 / 25.3, 3.98 / 21.8;
    480: 3.44 / 15.6, 4.51 / 26.1, 4.18 / 22.9, 4.49 / 25.0, 3.88 / 21.5; 640: 3.41 / 15.5,
    4.41 / 25.8, 4.13 / 22.4, 4.46 / 25.0, 3.86 / 21.4; 960: 3.31 / 15.1 / 98.5, 4.38 / 25.1 /
    89.3, 4.05 / 22.1 / 96.8, 4.40 / 24.6 / 96.4, 3.80 / 21.1 / 98.1; 1280: 3.28 / 14.9, 4.33 /
    25.5, 4.03 / 21.6, 4.40 / 24.9, 3.71 / 20.9; 1920: 3.28 / 14.9, 4.33 / 25.2, 4.02 / 21.6,
    4.33 / 24.2, 3.73 / 20.8 (the gain flattens past 960: 960 kept);
  at 960 points, rounds 3: 3.15 / 13.6 / 98.9, 4.11 / 22.6 / 89.8, 3.80 / 19.6 / 97.3, 4.17 /
    22.3 / 96.9, 3.60 / 19.7 / 98.4; weight 480: 3.17 / 14.3, 4.25 / 24.5, 3.92 / 21.2, 4.26 /
    23.9, 3.63 / 20.4; rounds 4: 3.05 / 12.9 / 99.1, 3.96 / 21.0 / 90.1, 3.73 / 19.0 / 97.3,
    4.07 / 22.1 / 96.9, 3.54 / 19.2 / 98.5; rounds 3, weight 480: 2.97 / 12.8, 3.98 / 22.0,
    3.67 / 19.0, 4.01 / 21.9, 3.48 / 19.3; rounds 4, weight 480: 2.88 / 12.1 / 99.1, 3.83 /
    20.4 / 90.0, 3.54 / 17.9 / 97.4, 3.85 / 20.2 / 97.2, 3.43 / 18.5 / 98.6; rounds 5, weight
    480: 2.84 / 11.7 / 99.2, 3.68 / 19.3 / 90.2, 3.47 / 17.3 / 97.5, 3.74 / 19.2 / 97.3, 3.38 /
    18.0 / 98.8, shipped then (960 points, 5 rounds, weight 480).
Their cost is the rounds' matches and solves, `edgemocap bench --no-reference` alternated with
the code before (two pairs): "solve" median 1.75 / 1.94 -> 2.98 / 3.14 ms, KNN + prior + solve
3.1-3.3 -> 4.3-4.5 ms (target 5), pipelined 221 / 163 -> 133 / 142 fps (target 120).
Then the same work made cheaper, the same poses (the walk 1.3072985 deg / 7.9007708 mm before
and after): the match works out each primitive's constants once (`_primitive_table`: the ray
distance with one division, not four, and a sqrt fewer), tests the bounding spheres on squared
distances and tries first each point's primitive of the round before (`nearest`); the solver
sums the depth rows per subtree (`solver._depth_normal_equations`), takes one log per 8 points
and caches the prior's matrix for the frame. A 960-point match 0.30 -> 0.09 ms, a
linearisation with the points 58 -> 44 us; the walk's solve stage, alternated with the code
before (three pairs of runs, ms a frame): 3.21 / 3.28 / 3.36 -> 1.69 / 1.70 / 2.14.
Each round still moved the pose at five: the ICP had not converged. More rounds of 2
linearisations each, measured then (tuning, three seeds, the same five scenes):
  rounds 8 of 3: 2.74 / 11.1 / 99.3, 3.66 / 18.9 / 90.1, 3.30 / 15.6 / 97.8, 3.57 / 17.6 / 97.7,
    3.31 / 17.5 / 98.9; rounds 8 of 2: 2.77 / 11.2 / 99.3, 3.70 / 19.2 / 90.1, 3.33 / 15.9 /
    97.8, 3.55 / 17.2 / 97.8, 3.32 / 17.5 / 98.9; rounds 10 of 2: 2.74 / 10.9 / 99.3, 3.64 /
    18.6 / 90.2, 3.28 / 15.5 / 97.8, 3.53 / 17.2 / 97.7, 3.29 / 17.3 / 98.9; rounds 12 of 2
    (two scenes): 2.65 / 10.7 / 99.3, 3.67 / 18.6 / 90.2.
By the sixth round of 2 most frames have settled (16_32, 10 rounds: the anchors' largest move
a round, median 22.4, 5.5, 2.3, 1.1, 0.6, 0.3 ... 0.0 mm; the round's solve converged at its
first linearisation on 0, 0, 1, 9, 59, 82 ... 99% of frames), so the rounds stop once one
converges at its first linearisation (`stop_converged`; the next match would be the same):
  rounds up to 10 of 2 with the stop: 2.68 / 10.9 / 99.3, 3.68 / 19.1 / 90.1, 3.29 / 15.6 /
    97.9, 3.54 / 17.2 / 97.6, 3.29 / 17.3 / 98.9, shipped: better than five of 3 in every
    figure but crossing the room's mAP (-0.1), about as good as ten rounds without the stop,
    for 5.4 / 6.2 / 8.6 rounds a frame (16_32 / 05_04 / 135_11; 9.9 / 11.4 / 16.5
    linearisations, against 15 for five of 3). `edgemocap bench --no-reference`, alternated in
    the same minutes (a slow stretch), "solve" median: five of 3 3.14 / 3.30 / 2.38 ms, up to
    ten of 2 with the stop 2.86 / 2.88 / 3.11, ten of 2 without it 3.59 / 3.51 / 7.10, the code
    before the cheaper match 4.77 / 4.63 / 4.45.
  up to 14 with the stop (four scenes): 2.67 / 10.8 / 99.3, 3.73 / 19.3 / 90.0, 3.28 / 15.3 /
    97.9, 3.57 / 18.3 / 97.4: worse crossing the room and from behind, 10 kept.
The points spread part by part over the forest's labels instead, each part given at least 64
of the 960 (feet and forearms get more than their area's share): treadmill 2.76 / 10.8 / 99.3
against 2.68 / 10.9 / 99.3, the feet the same (foot DoFs within 0.2 deg), the right upper arm
1 deg worse (its mislabelled pixels): dropped.
The weight re-chosen once the solver's smoothness and prior weights had moved (8 and 10, from
1 and 20: `solver.LAMBDA_SMOOTH`, `solver.LAMBDA_PRIOR`), and the markers' weight with it
(`solver.LAMBDA_MARKERS`), tuning, three seeds, the five scenes in the order above:
  480 (before): 2.40 / 9.7 / 99.4, 3.50 / 18.3 / 90.1, 3.02 / 13.8 / 98.3, 3.45 / 18.3 / 97.4,
    3.09 / 16.3 / 99.1; 720: 2.27 / 9.1 / 99.5, 3.39 / 17.6 / 90.1, 2.89 / 12.6 / 98.4, 3.34 /
    17.9 / 97.4, 3.04 / 15.9 / 99.1; 1080: 2.20 / 8.8 / 99.5, 3.36 / 17.3 / 90.1, 2.82 / 12.2 /
    98.4, 3.25 / 16.7 / 97.4, 3.04 / 15.7 / 99.0; 1600: 2.18 / 8.6 / 99.5, 3.41 / 17.6 / 90.0,
    2.85 / 12.3 / 98.4, 3.25 / 16.5 / 97.5, 3.05 / 15.5 / 99.0; 2400: 2.21 / 8.6 / 99.5, 3.48 /
    17.7 / 90.0, 2.81 / 11.8 / 98.6, 3.28 / 16.2 / 97.5, 3.10 / 15.5 / 99.1;
  at 1080, the prior's weight 15: 2.23 / 9.0 / 99.5, 3.34 / 17.7 / 90.0, 2.83 / 12.4 / 98.4,
    3.12 / 15.9 / 97.6, 3.00 / 15.7 / 99.1; the smoothness weight 12: 2.18 / 8.6 / 99.5, 3.33 /
    16.9 / 90.1, 2.83 / 12.3 / 98.5, 3.20 / 16.3 / 97.4, 3.00 / 15.5 / 99.1;
  at 1080, the markers' weight 0.8 (against 1.25): 2.13 / 8.4 / 99.6, 3.27 / 16.7 / 90.1, 2.74 /
    11.8 / 98.5, 3.07 / 15.4 / 97.5, 2.95 / 15.2 / 99.2; 0.5 (shipped): 2.11 / 8.2 / 99.6, 3.16 /
    15.7 / 90.3, 2.75 / 12.0 / 98.4, 3.02 / 14.8 / 97.7, 2.95 / 15.1 / 99.2; 0.3: 2.09 / 8.0 /
    99.7, 3.18 / 15.9 / 90.3, 2.80 / 12.6 / 98.3, 3.06 / 15.5 / 97.4, 2.91 / 14.8 / 99.3.
The depth alone past 1080 levels off, but the markers' lower weight (every other term stronger
against them) gains in every scene: the markers, each the blurred mean of a part's pixels, now
mostly place the body for the first match, and the points hold the angles (against 480 and
1.25, on the treadmill every one of the 14 motions better; feet pitch 4.6 -> 3.5-3.7 deg, the
right elbow 3.24 -> 2.58, head yaw 8.08 -> 7.45). (Commands: `edgemocap eval --experiment
crossval --frames 120 --seeds 3 --motions [tuning] [scene] --depth-weight W --markers-weight W`
(`--prior-weight`, `--smoothness-weight`); run then through a scratch wrapper setting the
same fields.)

Along the camera's ray. A depth camera's noise moves a point along its ray, not along the
surface normal. Matched to the nearest surface point (radially from the primitive's axis, as
first built), a point pushed into a small curved primitive lands on another side of it, or on
another primitive, while one pushed out lands near where it came from: on average the data
look outside the body (the bundled walk's frame, points moved 15 mm along their rays either
way: -6.5 mm, tests/test_depth_term.py), and the fit swells the body towards the camera. The
feet, the smallest primitives, seen end on, took it as pitch. Held out, noise seed 0, the
signed error of the feet's pitch (lfoot.rx / rfoot.rx, deg, toes up < 0) was -1.70 / -1.79 on
02_01, -1.63 / -2.24 on 16_16, -1.62 / -2.65 on 16_08, -1.35 / -1.47 on 16_02; the same with
perfect markers (`--feed anchors`: -2.15 / -1.83, -1.40 / -1.87, -2.45 / -2.34, -1.34 /
-1.37), and with them but without the prior (IK: -1.95 / -1.32 on 02_01, -1.59 / -2.74 on
16_08, -1.37 / -1.35 on 16_02); gone without the depth term (IK, perfect markers: -0.49 ..
+0.07) or without the sensor's Gaussian noise (-0.13 .. +0.29; its holes alone: the same),
so the depth term's matching. The floor's cut (points within `floor_margin_m` of the floor are
the floor's, so the noise decides which of a foot's lowest points are kept) added a little
(margin 2 / 5 / 8 cm: 02_01 -1.60 / -1.81, -1.95 / -1.32, -1.83 / -1.68; 16_02 -1.02 / -1.13,
-1.37 / -1.35, -3.38 / -4.21); matches left out below 6 or 8 cm, or where the ray grazes the
surface, did not help. In one frame (held out 16_02) the depth energy over the feet's pitch
had its minimum 0.85-1.05 deg toes up with the noise and at the truth without it; left out,
the points on the toes' end cap (the data there 4-7 mm outside on average) took it to -0.3 ..
+0.15.
Now a point is matched where the camera's ray through it first enters a primitive within
`ray_gate_m` of it (`_first_entry`: the surface a camera would see there), and only without
such an entry to the nearest surface point: at the pose a frame was rendered from, a point
moved along its ray lands on the surface point it came from, its residual as far one way as
the other (tests/test_depth_term.py). Tuning, treadmill, one noise seed, deg / MPJPE mm /
mAP@10cm % (`edgemocap eval --experiment crossval --frames 120 --motions [tuning]`): matched
from the axes 1.31 / 6.55 / 99.89 (markers only: 7.06 / 23.2; markers + prior 1.51 / 7.6);
along the ray, the primitive the axes' match chose, no gate 1.18 / 6.02 / 99.67 (markers only
4.12 / 12.4, markers + prior 1.20 / 5.9; every motion better but 127_31, 12.4 -> 24.4 mm,
started with the legs wrong), gate 3 cm 1.15 / 5.51 / 99.86; the first entry of any
primitive, gate 3 cm 1.08 / 5.01 / 99.66 (13 of 14 motions better again, 127_31 22 mm: its
first frames again), gate 2 cm 1.05 / 4.29 / 99.87, every motion better than from the axes
(127_31 7.5 mm), shipped; three seeds 1.08 / 4.58 / 99.84. With perfect markers and no prior
the held-out feet's pitch error is halved (02_01 -0.71 / -0.55, 16_08 -0.70 / -1.47, 16_02
-0.90 / -0.94; the primitive the axes chose, no gate); as shipped (the forest's markers, seed
0) the feet's pitch bias went -1.70 / -1.79 -> -0.53 / -0.75 on 02_01, -1.63 / -2.24 -> -0.73
/ -1.13 on 16_16, -1.62 / -2.65 -> -0.83 / -1.39 on 16_08, -1.35 / -1.47 -> -0.48 / -0.57 on
16_02 (what is left: the points whose ray entry is past the gate, matched as before, and the
floor's cut). Probed on top, not shipped: matches whose surface point lies under 6.5 cm (the
floor's margin + 1.5 cm, where the noise decides what the cut keeps) left out, tuning, one
seed, treadmill 1.05 / 4.29 / 99.87 -> 1.21 / 4.64 / 99.86, the feet worse (right foot's
pitch 2.19 -> 4.04 deg): the feet need their lowest points.
Probed last, not shipped yet (a lead): matched along the rays only while tracking, from the
axes at a (re)initialisation (the depth check's restarts included), where the pose can be far
off. Tuning, one seed, treadmill, gate 2 / 3 / 4 / 6 / 10 cm: 1.05 / 4.30 / 99.87, 0.97 / 3.85
/ 99.92, 0.93 / 3.68 / 99.92, 0.92 / 3.64 / 99.90, 0.92 / 3.63 / 99.90 (against 1.05 / 4.29 /
99.87 shipped; a patch to `PoseEstimator.estimate` at 4 cm reproduced the probe). But three
of the depth check's tests then fail: the pose tracked turned round is no longer restarted (no
restart kept), the arms labelled wrong side-on restarted to 70 mm against 107 (not 2x), the
legs exchanged 39 mm against 65 with and without the fourth restart (25 / 49 shipped): the
restarts, initialisations matched from the axes, lose against a tracked pose matched along the
rays. The other scenes, the restarts' own matching and the tests were not worked through. (The tuning run of the shipped
code reproduced the one before the match's speed-ups to the digit.) A match costs about 1.8x (960 points,
0.24 against 0.135 ms: `_camera_in_primitives` works out the camera in each primitive's frame
once, and the radial search is skipped where the ray finds an entry).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from edgemocap._numba import jit
from edgemocap.body.model import BodyModel
from edgemocap.errors import ConfigError
from edgemocap.frames import CameraIntrinsics
from edgemocap.markers import _backproject
from edgemocap.solver import SurfacePoints


@dataclass(frozen=True)
class DepthTermParams:
    """enabled: fit the depth points after the markers' solve; n_points: depth points per
    frame; weight: lambda_depth, the term's total weight (the 15 markers weigh 0.5 each);
    sigma_m: the Lorentzian's scale on the point-to-plane distance; max_distance_m: matches
    farther from the surface are left out; rounds: match-and-solve rounds per frame;
    iterations: LM linearisations per round; markers_iterations: at most this many for the
    markers' solve before the rounds while tracking with the prior (the initialisation's
    solves, and IK without the prior, keep the solver's `max_iterations`); stop_converged:
    end the rounds early once a round's solve converges at its first linearisation (the pose
    barely moved, so the next match would be the same: `rounds` is then a cap; with the
    prior on: IK, the ablation without it, runs every round); ray_gate_m: a point is matched
    where its camera ray enters the nearest primitive when that is within this distance of it,
    else from the primitive's axis as before (0: always from the axis; module doc, "along the
    camera's ray")."""

    enabled: bool = True
    n_points: int = 960
    weight: float = 1080.0  # 480 until the markers' weight 0.5 (module doc)
    sigma_m: float = 0.02
    max_distance_m: float = 0.15
    rounds: int = 10
    iterations: int = 2
    markers_iterations: int = 1
    stop_converged: bool = True
    ray_gate_m: float = 0.02

    def __post_init__(self):
        if min(self.n_points, self.rounds, self.iterations, self.markers_iterations) < 1:
            raise ConfigError("depth_term.n_points, rounds, iterations and markers_iterations "
                              "must be >= 1")
        if self.weight < 0:
            raise ConfigError("depth_term.weight must be >= 0")
        if self.sigma_m <= 0 or self.max_distance_m <= 0:
            raise ConfigError("depth_term.sigma_m and max_distance_m must be > 0")
        if not self.ray_gate_m >= 0:
            raise ConfigError("depth_term.ray_gate_m must be >= 0")


class DepthPoints(NamedTuple):
    """The person's depth points of one frame for the depth term: points (D, 3) and the camera
    centre (3,) they were seen from, both in the world frame."""

    points: np.ndarray
    camera: np.ndarray


@jit
def _spread_pixels(depth, mask, top, left, bottom, right, n_points, rows, cols):
    """The (i * count / n)-th of the count mask pixels with depth in the box, raster order."""
    count = 0
    for r in range(top, bottom):
        for c in range(left, right):
            if mask[r, c] and depth[r, c] > 0.0:
                count += 1
    n = min(count, n_points)
    k = 0  # pixels seen so far
    j = 0  # points taken
    for r in range(top, bottom):
        for c in range(left, right):
            if mask[r, c] and depth[r, c] > 0.0:
                # take pixel k when it is the j-th pick: floor(j * (count - 1) / (n - 1))
                while j < n and (j * (count - 1)) // max(n - 1, 1) == k:
                    rows[j] = r
                    cols[j] = c
                    j += 1
                k += 1
    return n


def person_points(depth: np.ndarray, mask: np.ndarray, intrinsics, n_points: int,
                  bbox=None) -> np.ndarray:
    """(<= n_points, 3) camera-frame points (metres) spread evenly over the mask's pixels with
    depth, inside bbox (top, left, bottom, right) if given (raster order: the same pixels for
    the same mask)."""
    top, left, bottom, right = bbox if bbox is not None else (0, 0, *mask.shape)
    rows = np.empty(n_points, np.int64)
    cols = np.empty(n_points, np.int64)
    n = _spread_pixels(depth, mask, int(top), int(left), int(bottom), int(right), int(n_points),
                       rows, cols)
    points, area = np.empty((n, 3)), np.empty(n)  # the pixels' areas are not needed here
    _backproject(rows[:n], cols[:n], depth, intrinsics.fx, intrinsics.fy, intrinsics.cx,
                 intrinsics.cy, 1, points, area)
    return points


# `_primitive_table` rows: each primitive's axis length, the inverse squared radii of its
# scaled capsule (u, v, and w past the ends), its bounding sphere's centre and radius
_LENGTH, _INV_U2, _INV_V2, _INV_W2, _CENTRE, _BOUND = 0, 1, 2, 3, 4, 7
_TABLE_COLUMNS = 8


@jit
def _primitive_table(p0, p1, radii):
    """Per-primitive constants of one match (`_LENGTH` ... `_BOUND`), worked out once instead
    of per point: the ray distance then takes no division but one."""
    n_prims = p0.shape[0]
    table = np.empty((_TABLE_COLUMNS, n_prims))  # a row per constant: each row contiguous
    for i in range(n_prims):
        length = np.sqrt((p1[i, 0] - p0[i, 0]) ** 2 + (p1[i, 1] - p0[i, 1]) ** 2
                         + (p1[i, 2] - p0[i, 2]) ** 2)
        rc = min(radii[i, 0], radii[i, 1])
        table[_LENGTH, i] = length
        table[_INV_U2, i] = 1.0 / radii[i, 0] ** 2
        table[_INV_V2, i] = 1.0 / radii[i, 1] ** 2
        table[_INV_W2, i] = 1.0 / rc ** 2
        for k in range(3):
            table[_CENTRE + k, i] = 0.5 * (p0[i, k] + p1[i, k])
        table[_BOUND, i] = 0.5 * length + max(radii[i, 0], radii[i, 1])
    return table


@jit
def _in_frame(points, j, p0, axes, i):
    """Point j in primitive i's (u, v, w) frame from its p0: (y0, y1, y2)."""
    y0 = y1 = y2 = 0.0
    for k in range(3):
        x = points[j, k] - p0[i, k]
        y0 += axes[i, 0, k] * x
        y1 += axes[i, 1, k] * x
        y2 += axes[i, 2, k] * x
    return y0, y1, y2


@jit
def _from_axis(points, j, p0, axes, table, i):
    """Point j in primitive i's (u, v, w) frame, relative to the nearest point of its axis
    (t along w): (du, dv, dw, t, rho2), rho2 the squared scaled distance from the axis (1 on
    the surface, the scaled capsule of `edgemocap.body.model`)."""
    y0, y1, y2 = _in_frame(points, j, p0, axes, i)
    t = min(max(y2, 0.0), table[_LENGTH, i])
    du, dv, dw = y0, y1, y2 - t
    rho2 = du * du * table[_INV_U2, i] + dv * dv * table[_INV_V2, i] + dw * dw * table[_INV_W2, i]
    return du, dv, dw, t, rho2


@jit
def _ray_distance(points, j, p0, axes, table, i):
    """Point j's distance from primitive i's surface along the ray from its axis (`_from_axis`;
    inf on the axis itself, where the ray has no direction): |r - r / rho|, r the distance
    from the axis."""
    du, dv, dw, _t, rho2 = _from_axis(points, j, p0, axes, table, i)
    if rho2 < 1e-18:
        return np.inf
    r2 = du * du + dv * dv + dw * dw
    return abs(np.sqrt(r2) - np.sqrt(r2 / rho2))


@jit
def _camera_in_primitives(camera, p0, axes):
    """(n_prims, 3) the camera's centre in each primitive's (u, v, w) frame from its p0: worked
    out once a match, so a point's ray costs its own coordinates only (`_camera_ray_hit`)."""
    n_prims = p0.shape[0]
    out = np.empty((n_prims, 3))
    for i in range(n_prims):
        for a in range(3):
            out[i, a] = (axes[i, a, 0] * (camera[0] - p0[i, 0]) + axes[i, a, 1]
                         * (camera[1] - p0[i, 1]) + axes[i, a, 2] * (camera[2] - p0[i, 2]))
    return out


@jit
def _camera_ray_hit(y0, y1, y2, camera_uvw, table, i):
    """Where the camera's ray through a point first enters primitive i: (lam, su, sv, sw), lam
    the ray's parameter there (0 at the camera, 1 at the point; inf: the ray misses) and (su,
    sv, sw) the surface point, both the point (y0, y1, y2) and the surface point in the
    primitive's (u, v, w) frame from its p0 (camera_uvw: `_camera_in_primitives`). Scaled by
    its radii (u / ru, v / rv, w / rc) the primitive is a capsule of radius 1 whose axis runs
    from 0 to length / rc along w: the entry is the least root over its cylinder and its two
    end spheres."""
    ru = 1.0 / np.sqrt(table[_INV_U2, i])
    rv = 1.0 / np.sqrt(table[_INV_V2, i])
    rc = 1.0 / np.sqrt(table[_INV_W2, i])
    top = table[_LENGTH, i] / rc
    c0, c1, c2 = camera_uvw[i, 0] / ru, camera_uvw[i, 1] / rv, camera_uvw[i, 2] / rc
    d0, d1, d2 = y0 / ru - c0, y1 / rv - c1, y2 / rc - c2
    lam = np.inf
    a = d0 * d0 + d1 * d1
    if a > 1e-18:  # the cylinder, entered between the end spheres' centres
        b = c0 * d0 + c1 * d1
        disc = b * b - a * (c0 * c0 + c1 * c1 - 1.0)
        if disc >= 0.0:
            root = (-b - np.sqrt(disc)) / a
            if 0.0 <= c2 + root * d2 <= top:
                lam = root
    dd = d0 * d0 + d1 * d1 + d2 * d2
    for centre in (0.0, top):  # an end sphere, entered beyond its end of the cylinder
        e2 = c2 - centre
        b = c0 * d0 + c1 * d1 + e2 * d2
        disc = b * b - dd * (c0 * c0 + c1 * c1 + e2 * e2 - 1.0)
        if disc >= 0.0:
            root = (-b - np.sqrt(disc)) / dd
            z = c2 + root * d2
            if root < lam and ((centre == 0.0 and z <= 0.0) or (centre > 0.0 and z >= top)):
                lam = root
    if lam == np.inf:
        return lam, 0.0, 0.0, 0.0
    return lam, (c0 + lam * d0) * ru, (c1 + lam * d1) * rv, (c2 + lam * d2) * rc


@jit
def _first_entry(points, j, camera, camera_uvw, p0, axes, table, d2, ray_gate):
    """The camera's ray through point j: where it first enters a primitive within ray_gate of
    the point (|lam - 1| times the camera's distance), as (primitive, su, sv, sw) in that
    primitive's frame from its p0 (`_camera_ray_hit`); (-1, 0, 0, 0) if it enters none there.
    d2: the point's squared distances to the primitives' bounding-sphere centres. Only a
    primitive whose axis the point is within its larger radius + ray_gate of can have such an
    entry, so the others are not tried."""
    seen = np.sqrt((points[j, 0] - camera[0]) ** 2 + (points[j, 1] - camera[1]) ** 2
                   + (points[j, 2] - camera[2]) ** 2)
    first = np.inf
    found, su, sv, sw = -1, 0.0, 0.0, 0.0
    for k in range(p0.shape[0]):
        if d2[k] > (table[_BOUND, k] + ray_gate) ** 2:
            continue
        y0, y1, y2 = _in_frame(points, j, p0, axes, k)
        along = y2 - min(max(y2, 0.0), table[_LENGTH, k])
        reach = table[_BOUND, k] - 0.5 * table[_LENGTH, k] + ray_gate  # larger radius + gate
        if y0 * y0 + y1 * y1 + along * along > reach * reach:
            continue
        lam, hu, hv, hw = _camera_ray_hit(y0, y1, y2, camera_uvw, table, k)
        if lam < first and abs(lam - 1.0) * seen <= ray_gate:
            first, found, su, sv, sw = lam, k, hu, hv, hw
    return found, su, sv, sw


@jit
def _match_surface(points, p0, p1, radii, axes, t_p0, t_axes, max_distance, camera, ray_gate,
                   bone_of, nearest, bones, offsets, targets, normals):
    """Each point's nearest primitive surface point (the distance approximated along the ray
    from the capsule's axis, `_from_axis`): its bone, its rest-frame offset from the bone
    start, the unit normal there (world). The n points within max_distance are written to the
    first n rows of bones, offsets, targets (the point itself) and normals, in order; returns n.
    With ray_gate > 0 the surface point is instead where the camera's ray through the point
    (from `camera`, in the points' frame) first enters a primitive within ray_gate of the
    point, when one does (`DepthTermParams.ray_gate_m`): the surface a camera would see there.

    A primitive lies within its bounding sphere (centre the axis' midpoint, radius half its
    length + its larger radius), so a point at distance d from that sphere is at least d from
    the primitive's surface along any ray; primitives farther than the best so far (or than
    max_distance) are skipped, the best tried first: nearest[j] if >= 0 (the point's primitive
    in the round before: the pose moved little), else the previous point's (raster order:
    usually the same part). The same matches as trying them all (ties to the lower index as
    there), whatever is tried first; nearest[j] is left the point's primitive (-1: none)."""
    n_prims = p0.shape[0]
    table = _primitive_table(p0, p1, radii)
    cx, cy, cz, bound = table[_CENTRE], table[_CENTRE + 1], table[_CENTRE + 2], table[_BOUND]
    reach2 = (bound + max_distance) ** 2  # the sphere tests below without a sqrt
    d2 = np.empty(n_prims)  # one point's squared distances to the centres
    camera_uvw = _camera_in_primitives(camera, p0, axes) if ray_gate > 0.0 else np.zeros((1, 3))
    last = 0
    n_kept = 0
    for j in range(points.shape[0]):
        x, y, z = points[j, 0], points[j, 1], points[j, 2]
        for i in range(n_prims):  # branch-free: the compiler vectorises it
            d2[i] = (x - cx[i]) ** 2 + (y - cy[i]) ** 2 + (z - cz[i]) ** 2
        i = -1
        if ray_gate > 0.0:  # the visible surface on the camera's ray (module doc)
            i, su, sv, sw = _first_entry(points, j, camera, camera_uvw, p0, axes, table, d2,
                                         ray_gate)
        if i >= 0:
            nearest[j] = last = i
            t = min(max(sw, 0.0), table[_LENGTH, i])
            du, dv, dw = su, sv, sw - t  # from the axis, as `_from_axis` gives them
        else:  # the nearest surface point, found along the ray from the axis
            best = np.inf
            best_i = -1
            if nearest[j] >= 0:
                last = nearest[j]
            for n in range(n_prims):
                i = last if n == 0 else (n - 1 if n <= last else n)  # `last` first, then in order
                # |x - c| - bound > best <=> |x - c|^2 > (best + bound)^2, both sides >= 0
                if d2[i] > reach2[i] or d2[i] > (best + bound[i]) ** 2:
                    continue
                dist = _ray_distance(points, j, p0, axes, table, i)
                if dist < best or (dist == best and i < best_i):
                    best = dist
                    best_i = i
            nearest[j] = best_i
            if best_i >= 0:
                last = best_i
            if best_i < 0 or best > max_distance:
                continue
            i = best_i
            du, dv, dw, t, rho2 = _from_axis(points, j, p0, axes, table, i)
            rho = np.sqrt(rho2)
            # the surface point on the ray from the axis, in the primitive's (u, v, w) frame
            su, sv, sw = du / rho, dv / rho, t + dw / rho
        m = n_kept
        n_kept += 1
        nu, nv, nw = du * table[_INV_U2, i], dv * table[_INV_V2, i], dw * table[_INV_W2, i]
        nn = np.sqrt(nu * nu + nv * nv + nw * nw)
        nu, nv, nw = nu / nn, nv / nn, nw / nn
        bones[m] = bone_of[i]
        for k in range(3):
            targets[m, k] = points[j, k]
            normals[m, k] = axes[i, 0, k] * nu + axes[i, 1, k] * nv + axes[i, 2, k] * nw
        # rest frame: x_rest = t_p0 + W^T (x - p0), W^T v = A_rest^T (A v); (su, sv, sw) = A v
        for k in range(3):
            offsets[m, k] = t_p0[i, k] + t_axes[i, 0, k] * su + t_axes[i, 1, k] * sv \
                + t_axes[i, 2, k] * sw
    return n_kept


class SurfaceMatcher:
    """Matches depth points to the body surface of one skeleton (built once per actor)."""

    def __init__(self, skeleton, params: DepthTermParams = DepthTermParams(), shape=None):
        """shape: the performer's build (`BodyShape`, its height_scale 1: the skeleton is
        the performer's already), e.g. from calibration; None = the model's default."""
        self.params = params
        self.body = BodyModel(skeleton, shape)

    def match(self, pose: np.ndarray, points: np.ndarray,
              nearest: np.ndarray | None = None,
              camera: np.ndarray | None = None) -> SurfacePoints:
        """The `SurfacePoints` of depth points (D, 3) on the surface at `pose` (36,), both in
        the same frame; points far from the surface are left out. nearest: (D,) int32, each
        point's primitive in the previous match of the same points (-1 unknown), updated in
        place: the next round's match then tries it first (the same matches, found sooner).
        camera: (3,) the camera centre the points were seen from, in their frame: each point
        is then matched along its ray (`DepthTermParams.ray_gate_m`); None: from the axes."""
        prims = self.body.primitives(pose)
        t = self.body.templates
        points = np.ascontiguousarray(points, dtype=np.float64)
        n = points.shape[0]
        bones = np.empty(n, np.int32)
        offsets, targets, normals = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        if nearest is None:
            nearest = np.full(n, -1, np.int32)
        gate = self.params.ray_gate_m if camera is not None else 0.0
        camera = np.zeros(3) if camera is None else np.asarray(camera, dtype=np.float64)
        n_kept = _match_surface(points, prims.p0, prims.p1, prims.radii, prims.axes, t.p0,
                                t.axes, self.params.max_distance_m, camera, gate, t.bone,
                                nearest, bones, offsets, targets, normals)
        return SurfacePoints(bones[:n_kept], offsets[:n_kept], targets[:n_kept],
                             normals[:n_kept], self.params.weight / max(n_kept, 1),
                             self.params.sigma_m)


def warmup() -> None:
    """Compile the sampling and matching kernels on tiny inputs."""
    depth = np.ones((2, 2), np.float32)
    _spread_pixels(depth, depth > 0, 0, 0, 2, 2, 2, np.empty(2, np.int64), np.empty(2, np.int64))
    person_points(depth, depth > 0, CameraIntrinsics(2, 2, 1.0, 1.0, 0.5, 0.5), 2)
    axes = np.eye(3)[None].copy()
    one = np.zeros((1, 3))
    _match_surface(np.array([[0.1, 0.0, 0.5]]), one, np.array([[0.0, 0.0, 1.0]]),
                   np.full((1, 2), 0.05), axes, one, axes, 0.15, np.zeros(3), 0.03,
                   np.zeros(1, np.int32),
                   np.full(1, -1, np.int32), np.zeros(1, np.int32), np.zeros((1, 3)),
                   np.zeros((1, 3)), np.zeros((1, 3)))
