# The default pipeline: outlier-proof triangulation, then the least-squares palm pose and gradient IK on the
# cleaned points. The paper's LMS palm pose is available (--set pose.method=lms) but not yet the default: inside
# the two-step iteration its inlier choice re-weights e, so a frame whose finger points are mostly out of date
# can lock onto a wrong palm (demo: p95 palm error 33 deg vs 3 deg). One robust e shared by both steps comes with
# the GA IK issue, which also replaces the gradient IK here.
name: hand_multicam
description: default pipeline (robust triangulation, LS palm pose, gradient IK)
seed: 0
stages:
  - stage: sync            # group per-camera messages into multi-view frames by capture time
    method: time
    params: {tolerance_ms: null}          # null: half the frame period
  - stage: keypoints2d     # the 2D keypoints recorded in the session
    method: recorded
    params: {min_score: 0.0}
  - stage: undistort
    method: newton
  - stage: triangulate    # best-supported camera pair per point, refit on the consistent views
    method: robust
    params: {threshold_px: null, noise_px: 1.0, min_views: 2, max_pairs: 28, refine: true}
  - stage: hand_model      # subject bone lengths: medians of triangulated segment lengths over the session
    method: median
    params: {side: right, min_samples: 10, couple_dip: true}
  - stage: pose            # G(theta)
    method: ls
  - stage: ik              # L(R, T)
    method: lm
    params: {max_nfev: 100, fingertips_only: false}
  - stage: solve           # alternate G and L per frame until e changes by less than tolerance (relative)
    method: alternate
    params: {max_iterations: 10, tolerance: 0.001, min_palm_points: 3, restart_after_unsolved: true}
  - stage: export
    method: csv
    params: {filename: hand.csv}
