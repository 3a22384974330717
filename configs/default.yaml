# Default configuration of `vio run`. Every option is documented with its unit.
# CLI flags override these; `vio run --config my.yaml` overlays a user file on this one.
# Sign convention everywhere: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms).

td:
  mode: online            # fixed | online: estimate td (and enabled time models) in the window
  init_ms: 0.0            # [ms] initial td (or the fixed value in fixed mode)
  prior_sigma_ms: 30.0    # [ms] sigma of the initial td prior (>= 30 ms so 30 ms offsets are found)
  random_walk_ms_per_sqrt_s: 0.003  # [ms/sqrt(s)] td random walk: lets a slowly drifting offset be tracked (0.18 ms an hour; use --model clock_drift for ppm-level drift). It also floors td's sigma where the information rate balances it: 0.01 held OpenVINS's sequence at ~0.05 ms from 30 s on (its Cramer-Rao bound 0.013 ms at 120 s, OpenVINS's filter 0.021); 0.003: td RMS over its second half 0.0213 -> 0.0146 ms (OpenVINS 0.0214), final sigma 0.053 -> 0.027 ms (error +0.0151 -> +0.0154 ms), ATE 0.0775 -> 0.0782 m; NEES (10 seeds) td 0.95 -> 0.99, position 3.00 -> 2.99, yaw 0.76 -> 0.82; real V1_01 td and its 15/30 ms shifts within 0.01 ms of 0.01's
  gate_sigma_ms: 12.0     # [ms] td is updated only when the window alone pins it to better than this (a straight drive: > 27 ms; 12 ms lets a 25-track V1_01-like figure-8 estimate 78 % of its frames instead of 16 %)
  gate_hysteresis: 1.5    # [-] ... and, once estimating, goes on until the window's sigma exceeds this x gate_sigma_ms (without it a V1_01-like figure-8 flipped 21 times between held and estimating, 30 % outliers 40 times)
  excitation_imu_spread: 3.0  # [-] ... and only when the IMU departs from constant velocity: the larger RMS spread of the gyro or accelerometer 50 ms means over the window, in units of their white noise (sensor.yaml densities), reaches this (constant velocity: 1.0; a 1 m/s slalom >= 3.7 in its accelerometer, >= 37 in its gyro; real V1_01 >= 14) ...
  excitation_min_rate_dps: 0.5  # [deg/s] ... or the mean bias-corrected rotation rate reaches this (a steady turn has no spread); straight constant speed makes td unobservable at every order (a time shift is a shift along the track), and the window's own sigma there fell 95 -> 9 ms in 30 s from estimate errors alone
  recut_threshold_ms: 0.5 # [ms] re-cut the preintegration intervals when td moves more than this since a keyframe's were cut; below it the first-order shift stands for the re-cut: its error is 1/2 (image acceleration) d^2, at most 0.0013 px on a 3.4 m/s slalom, 0.0095 px on the vigorous 'shake' route (tests/test_recut_threshold.py); 0.1 re-cut a 60 s 1.4 m/s slalom 118 times (0.5: 51, td and ATE the same to the printed digits; with the satellites' kept preintegrations and the hand-encoded vio.mcap 2-12 % less CPU there, median 5 %, 6-11 % on a 30 s motion start), real V1_01 82 -> 42 times (td within 0.01 ms); init_bench's parked-with-vibration case over 10 seeds: mean |td err| 0.77 -> 0.75 ms, ATE 12.5 -> 13.5 mm (sigma ~0.57 ms each)
  settled_threshold_ms: 0.1  # [ms] td counts as moving while a solve moves it more than this: the solve gets window.max_iterations_td_moving, the next frame is not propagated
  detect_steps: true      # td online: detect clock steps (also `--model clock_step`)
  step_k: 6.0             # [-] clock step: the newest step_frames frames, given a td of their own, differ by more than this x sigma ...
  step_min_ms: 5.0        # [ms] ... and more than this ...
  step_frames: 3          # [frames] ... (how many newest frames are tested)
  step_count: 2           # [frames] ... in this many consecutive frames
  step_max_ms: 250.0      # [ms] ... and less than this (beyond, the linearised test is no evidence); the newest frames must pin their own td to gate_sigma_ms
  step_sigma_ms: 30.0     # [ms] then td is re-opened with this prior sigma (status 'step' in td.csv)

models:                   # extra effect models (names of shared/FORMATS.md); `--model NAME` adds one
  enabled: []
  exposure_prior_sigma: 1.0          # [-] prior sigma of k in td = td0 + k*exposure
  clock_drift_prior_sigma_ppm: 200.0 # [ppm] prior sigma of the camera clock drift rate
  clock_drift_rw_factor: 0.01        # [-] td random-walk variance x this when the drift rate is a state
  rolling_shutter_prior_sigma_us: 60.0  # [us] prior sigma of the line time (0 = global shutter)
  extrinsics_prior_sigma_deg: 2.0    # [deg] prior sigma of the camera-IMU rotation correction
  extrinsics_prior_sigma_cm: 5.0     # [cm] prior sigma of the lever-arm correction
  imu_batch_gap_ratio: 0.2           # [-] stamps closer than this x nominal period are one burst
  frame_drops_gap_ratio: 1.5         # [-] camera stamp gaps above this x period are drops

window:
  size: 10                # [keyframes] sliding-window length
  start_size: 30          # [keyframes] ... after an initialisation from motion, up to this many while the newest state is less than start_span_s after the first (0: off) ...
  start_span_s: 8.0       # [s] ... the first seconds are written only once the data pins them (a motion start knows scale to 10-25 %) ...
  start_exit_rel_sigma: 0.015   # [-] ... or until the newest velocity's sigma along the motion is below this x the speed, the scale pinned (0.03 ended a 1.2 m/s figure-8's at 6.2 s: ATE 0.126 -> 0.155 m) ...
  start_exit_min_speed_m_s: 0.3 # [m/s] ... at a speed of at least this
  start_kf_spread: true     # ... and its free keyframe slots are spread over the rest of its span (at most kf_max_interval_s apart, unless the tracks thin out), so that start_size keyframes span start_span_s (by parallax a 1.2 m/s figure-8 keyframes ~8 times a second: 30 are 3.6 s, and its first seconds left the window with their scale 10-17 % short; false: off)
  td_size: 12            # [keyframes] ... and at least this many while td is estimated online and known to less than td_window_sigma_ms, unless kept landmarks are used (sparse tracks; 0: off): each track's landmark is then eliminated over more views, and more of td's information survives; measured on a 1.4 m/s slalom started in motion (30 s, 10 seeds): td sigma 0.70 -> 0.60 ms, mean |td error| 0.53 -> 0.35 ms, ATE 0.058 -> 0.050 m (14 keyframes: 0.56 ms, 0.40 ms, 0.049 m) ...
  td_window_sigma_ms: 0.1 # [ms] ... until td's sigma falls below 0.75 x this (td known to 0.1 ms is 0.3 mm of pose error at 3 m/s; OpenVINS's sequence gets there within seconds)
  kf_parallax_px: 20.0    # [px] a frame stays a keyframe if features moved this much since the last (0: every frame); 20 px: the window spans twice the time at the same cost (measured: ATE 0.105 -> 0.069 m on a 1.2 m/s figure-8, 0.131 -> 0.041 m on a 1.0 m/s slalom)
  kf_max_interval_s: 0.5  # [s] ... or this long has passed since the last keyframe
  satellites: true        # a frame that is no keyframe keeps its observations in the window as a satellite of the frames around it: its pose is the IMU's between them (no state of its own; vio.estimator.satellites), from start_span_s after an initialisation on ... Measured (30 s motion starts, td -12 ms, td_init 0): slalom 1.0 m/s (10 seeds) td sigma 1.09 -> 0.69 ms, |td err| 0.71 -> 0.56 ms; 3 seeds: slalom 1.4 |td err| 0.75 -> 0.49 ms, ATE 0.051 -> 0.043 m; 30 % bad matches 1.42 -> 0.84 ms, ATE 0.061 -> 0.043 m; real V1_01 sigma 0.178 -> 0.129 ms; OpenVINS's sequence unchanged (td is known to 0.15 ms within 8 s). CPU +30-70 % on gentle motion. false: they leave with it (VINS-Mono) ...
  satellites_kf_factor: 3.0  # [-] while satellites are made, keyframes this many times further apart (kf_parallax_px and kf_max_interval_s x it): the window spans 3x the time at the same state count, the dropped frames' observations stay. Measured (30 s motion starts, td -12 ms, td_init 0; x1 -> x3): slalom 1.0 m/s (10 seeds) |td err| 0.53 -> 0.29 ms, sigma 0.71 -> 0.50, NEES 0.91 -> 0.42; 3 seeds: slalom 1.4 0.43 -> 0.34, 30 % bad matches 0.49 -> 0.34, V1_01-like 0.37 -> 0.33, figure-8 1.2 0.38 -> 0.30 (ATE 0.048 -> 0.036 m), figure-8 2.0 0.07 -> 0.11; CPU +20-60 %. Before the satellites' rotation was bridged it was overconfident (x2 / x4 NEES 2.7 / 3.1)
  satellites_td_sigma_ms: 0.0  # [ms] ... only while td is estimated online and its sigma is above this (off once below 0.75 x this; 0: always). Always, with window.max_iterations_not_keyframe 0: OpenVINS's sequence td RMS over its second half 0.0146 -> 0.0114 ms, final error +0.0154 -> +0.0088 ms (sigma 0.027 -> 0.021), ATE 0.078 -> 0.048 m (0.2, td known to 0.15 ms within 8 s, made none there; 0.1 with every frame solved: real V1_01 sigma 0.107 ms, but 10 early satellites took OpenVINS's td RMS 0.0146 -> 0.0196 ms)
  satellites_imu_noise: false  # a satellite's pose carries the IMU's noise between its keyframe and it (a 6-dim nuisance of the vision system per satellite, vio.estimator.satellites.noise_cov). Off: measured negligible here and costly - on a 1.0 m/s slalom the IMU pins a satellite's rotation 8x better than its 150 tracks do (information 2.3e8 against 3e7 per rad^2), its position 1000x; with keyframes 3x apart (an experiment) td sigma 0.38 -> 0.37 ms at 6.5x the CPU. The ratio goes as 1/gyro density^2 (this is 1.7e-4 rad/s/sqrt(Hz)): switch it on for an IMU 3x noisier or more
  kept_landmarks: 40      # [count] at most this many points of tracks that outlive their first keyframe stay variables of the prior (OpenVINS's SLAM features), a long track one point (0: off, every chunk is marginalised with its first keyframe) ...
  kept_landmarks_max_tracks: 60  # [tracks/frame] ... only when the recording's median tracks per frame is at most this (0: whatever the count; summary.json kept_landmarks says what was used, median_tracks_per_frame why). Sparse tracks gain most: real V1_01 (24 tracks) ATE 32 -> 18 mm (15/30 ms late: 36/39 -> 19/27 mm, td shifts still within 0.02 ms), 25-track V1_01-like motion starts |td err| 0.64 -> 0.35 ms (3 seeds); at 150-250 tracks they cost: without first-estimate Jacobians the yaw drift on OpenVINS's 170 s sequence doubled (ATE 0.078 -> 0.112 m), 1.0-1.4 m/s motion starts ATE +15 %. CPU: real V1_01 11 -> 23 s
  kept_max_sigma_rel: 0.02  # [-] ... and only points the window's observations pin to this x their distance (weakest direction, mostly depth): the prior is linear in the point; unfiltered, points known to a few % biased the scale +0.5 % on a 1.4 m/s slalom (1 %: +0.1 %, but real V1_01 ATE 30 mm instead of 20)
  fej: false              # first-estimate Jacobians: every factor on a variable of the marginalisation prior takes its Jacobian at the prior's linearisation point of it (its first estimate), residuals at the current estimate (OpenVINS's FEJ). Off: on this estimator FEJ is worse (init_bench, 3 seeds: figure-8 1.2 m/s ATE 0.072 -> 0.201 m, V1_01-like 0.085 -> 0.326 m, slalom 1.0 m/s |td err| 0.25 -> 0.40 ms): the prior's states move 3-22 cm from their first estimates while the window is solved, so the IMU factors between a first-estimate state and a current one are linearised at inconsistent points
  landmark_damping_floor: 0.0  # [whitened information / m^2] added to every landmark block's LM damping (lam x its diagonal) while lam > 0; 1e-2 acts as a 10 m prior on the step only (not the solution): a point of two nearby views has almost no depth information and its Gauss-Newton step flies tens to thousands of metres, so 43 % of the LM tries of a 3.4 m/s 30 s slalom were refused (1 % with 1e-2; chi-square rejections 670 -> 350; 22 % less CPU). Off: on the backend benchmark's 60 s slalom ATE 5.48 -> 5.79 cm (td error -0.022 -> -0.047 ms), OpenVINS's sequence td RMS 0.0205 -> 0.0230 ms at the same speed; 1.2-1.4 m/s motion starts ATE 0.072 -> 0.069 / 0.042 -> 0.035 m (3 seeds)
  max_iterations: 3       # [-] Levenberg-Marquardt iterations per frame (most frames stop earlier). 2 is 20 % faster but worse on gentle motion (slalom 1.0 m/s |td err| 0.47 -> 0.77 ms, mean of 3 seeds)
  max_iterations_td_moving: 6  # [-] ... while td moves by more than td.settled_threshold_ms in the frame
  max_iterations_not_keyframe: 0  # [-] ... for a newest frame the next one will drop as no keyframe. 0: such a frame is not solved but IMU-propagated from the keyframe before it (its pose covariance carried through the IMU factor), once td is known to 1 ms and settled; as a satellite its observations enter the next keyframe's solve, so the window is solved at keyframes only (OpenVINS's sequence: 362 solves for 1703 frames). Measured against 1 (every frame solved, 1 iteration for these), 30 s motion starts: CPU -30 to -64 % (slalom 1.0 m/s 82 -> 37 s, slalom 1.4 68 -> 25 s, figure-8 1.2 51 -> 22 s), |td err| and ATE the same or better (10 seeds: slalom 1.0 0.29 -> 0.27 ms, ATE 0.066 m both; slalom 1.4 0.23 -> 0.22 ms, 0.036 -> 0.037 m; 6 seeds of 30 % bad matches 0.37 -> 0.28 ms, 0.044 -> 0.037 m, with the triangulation rounds of vio.estimator.landmarks); OpenVINS's sequence (with satellites_td_sigma_ms 0) 3.2x -> 3.6x real time per CPU-second. Without satellites (before them): OpenVINS's sequence ATE 0.078 -> 0.062 m but td RMS 0.021 -> 0.038 ms, the frames' observations then left unused. >= 1: that many Levenberg-Marquardt iterations for such a frame
  lm_lambda0: 1.0e-4      # [-] initial LM damping (relative to the diagonal)

vision:
  pixel_sigma_px: 1.0     # [px] observation noise (converted to normalised units with the focal)
  velocity: predicted     # image velocity in the td Jacobian: predicted (from the state's velocity
                          # and gyro: noise-free) | measured (finite differences of the
                          # neighbouring frames, excluding the observation's own pixel noise)
  huber_px: 2.0           # [px] robust (Huber) threshold on the whitened residual
  chi2_gate: 9.21         # [-] per-observation chi-square gate (2 dof, 99 %) to reject outliers
  presolve_gate_factor: 4.0  # [-] before the solve, observations beyond this x chi2_gate (the newest frame at its IMU-predicted pose; scaled by each frame's own spread) are rejected, and a triangulated point must fit its rays to this: gross mismatches must not get one solve to pull td
  min_parallax_deg: 1.0   # [deg] triangulation needs this much parallax
  min_depth_m: 0.2        # [m] points closer than this (or behind) are rejected
  max_depth_m: 80.0       # [m]

imu:
  noise_scale: 1.0        # [-] multiplies the sensor.yaml noise densities
  integration_sigma: 1.0e-4  # [-] GTSAM preintegration integration uncertainty (sqrt)
  gravity: 9.81           # [m/s^2]
  gap_periods: 5.0        # [-] IMU sample steps longer than this x the median period are gaps
  gap_accel_sigma: 2.0    # [m/s^2] across a gap the acceleration is unknown with this std ...
  gap_gyro_sigma: 0.5     # [rad/s] ... and the rotation rate with this (the window relies on vision there)
  remove_bad_samples: true  # drop clipped (saturated) and junk IMU samples, counted; the gaps are bridged
  spike_accel_m_s2: 30.0  # [m/s^2] a sample this far from the median of its 7 neighbours is junk (0: off)
  spike_gyro_rad_s: 5.0   # [rad/s] ... for the gyro
  rate_window_ms: 25.0    # [ms] body rates at a frame (image velocity for td, re-cut shifts) are IMU means over +- this (averages out rotor vibration)

failure:                  # failure detection after each frame (vio.health); on a failure the run re-initialises
  enabled: true
  max_accel_bias_m_s2: 2.5   # [m/s^2] |accelerometer bias| above this is a failure (VINS-Mono's limit)
  max_gyro_bias_rad_s: 1.0   # [rad/s] |gyro bias| above this is a failure (VINS-Mono's limit)
  max_speed_m_s: 50.0        # [m/s] |velocity| above this is a failure
  max_jump_m: 5.0            # [m] the newest pose moving more than this in one frame is a failure (VINS-Mono's limit)
  max_rotation_jump_deg: 50.0  # [deg] ... or turning more than this (VINS-Mono's limit)
  max_td_change_ms: 500.0    # [ms] td further than this from its start value is a failure
  max_vision_rms: 0.0        # [sigma] the window's whitened reprojection RMS above this ... (0: off; sane ~1.0, but real V1_01 reads 5-9 for 10 frames at take-off and recovers alone)
  vision_frames: 3           # [frames] ... in this many consecutive frames is a failure
  rewind_s: 1.0              # [s] re-anchor on the state at least this long before the failure (a divergence builds up over frames)
  reinit_delay_s: 1.0        # [s] the re-initialisation uses data from this long after the failure on (what broke the estimate may not be over)
  propagation_tolerance_m_s: 1.0  # [m/s] the IMU carries the old state to the new start only if its velocity there matches the new initialisation's within this (+ 3 sigma)
  max_reinits: 20            # [count] give up after this many re-initialisations

static:                   # zero-velocity detection (a parked robot must not drift)
  gyro_max_rad_s: 0.005   # [rad/s] max |mean gyro - gyro bias| over the frame interval ...
  accel_max_m_s2: 0.04    # [m/s^2] max |mean accel - accel bias - gravity in body| over the interval ...
  imu_window_s: 0.2       # [s] ... or over this much IMU before the frame when the interval is shorter (vibration averages out)
  max_velocity_m_s: 0.1   # [m/s] only a platform estimated slower than this can be declared static
  image_max_px: 2.0       # [px] max median feature displacement between frames (noise included)
  zupt_sigma_m_s: 0.005   # [m/s] sigma of the zero-velocity constraint
  still_pose_sigma_m: 0.001   # [m] sigma of the zero-motion constraint between a parked keyframe and the park's anchor keyframe (rotation: /1 m); relative, so it says nothing about the anchor's own tilt or position

init:
  still_s: 0.8            # [s] IMU span looked at for static initialisation
  image_still_px: 3.0     # [px] static init: median feature displacement from the first frame over still_s must stay below (0.7 px track noise gives ~1.5)
  motion_min_span_s: 1.0  # [s] initialisation from motion is first tried with this much data
  motion_max_span_s: 3.0  # [s] ... the window grows to this span, then slides forward
  motion_keyframes: 12    # [frames] frames of the window used (evenly spread in time)
  motion_retry_every: 5   # [frames] how often a failed initialisation from motion is retried
  motion_min_features: 12 # [count] tracks the reference pair / structure needs (at least; up to 30 when tracks are plentiful)
  motion_min_parallax_px: 6.0   # [px] rotation-compensated median parallax of the reference pair
  motion_max_scale_rel_sigma: 0.1  # [-] refuse when sigma(scale)/scale (posterior of the visual-inertial refinement) exceeds this ...
  motion_max_scale_rel_sigma_full: 0.3  # [-] ... or this, once the window spans motion_max_span_s (3 s of a 1.2 m/s figure-8 pin scale to 10-25 %: the seconds after it, with window.start_size, pin it better before those poses are written)
  td_search_ms: 250.0     # [ms] td online: motion init searches td within +- this of td.init_ms (rotations vs gyro, taken at a 3 sigma likelihood ratio only); a buffered USB camera can be 150-250 ms late
  td_search_near_ms: 60.0 # [ms] ... a minimum beyond +- this is taken only from the scan over everything since the first frame ...
  td_long_span_s: 10.0    # [s] ... (at most this span) ...
  td_long_spacing_s: 0.4  # [s] ... on frames this far apart (short intervals carry little: the signal is the change of the rate across one) ...
  td_long_max_sigma_ms: 10.0  # [ms] ... once it pins it to this sigma (one window's wide scan takes spurious dips: -121 / +74 ms for a true -12 on a 1.2 m/s figure-8)
  td_far_wait_s: 3.0      # [s] while a far minimum is not pinned, the initialisation waits at most this long, then goes on with the near search
  seed_landmarks: true    # motion init: start the window from the initialisation's landmarks (else it triangulates its own)
  give_up_after_s: 10.0   # [s] stop with the reason when not initialised this long after the first frame (0: never)
  bias_gyro_sigma: 0.01   # [rad/s] prior sigma of the initial gyro bias
  bias_accel_sigma: 0.2   # [m/s^2] prior sigma of the initial accel bias
  velocity_sigma: 0.05    # [m/s] prior sigma of the initial velocity (motion init: x10)

frontend:                 # image front end (used when there is no tracks.csv or --frontend klt); vio.frontend has no defaults of its own
  max_features: 150       # [count] features per frame (tracked + new)
  min_distance_px: 15     # [px] minimum distance between features (detection + mask)
  klt_win_px: 15          # [px] KLT window side (odd): smaller drifts less on small features, larger copes better with blur and large motion
  klt_levels: 3           # [count] pyramid levels above the base image (0 = no pyramid)
  fb_max_err_px: 1.0      # [px] forward-backward KLT round-trip limit
  ransac_thresh_px: 1.0   # [px] RANSAC epipolar distance (virtual pinhole, camera focal)
  normalize: true         # global gain normalisation against auto-exposure swings (before CLAHE)
  clahe: false            # CLAHE: amplifies sensor noise in texture-poor regions into spurious corners (measured: 2x pixel error on the simulator); off by default, the gain normalisation handles auto-exposure
  clahe_clip: 3.0         # [-] CLAHE clip limit
  clahe_tiles: 8          # [count] CLAHE tiles per image side
  highpass_px: 0          # [px] subtract the local mean over this box (0 = off)
  quality_level: 0.01     # [-] Shi-Tomasi threshold relative to the frame's strongest corner
  noise_snr: 2.0          # [-] corners must exceed this x the strongest corner pure sensor noise makes (99.9th percentile) at the image's noise level (0 = off)
  border_px: 3            # [px] tracks closer to the image edge are dropped
  subpix: true            # sub-pixel refinement of new features (Foerstner: corner or blob centre, whichever fits the gradients)
  refine_tracks: true     # re-locate tracked point-like features each frame (Foerstner, <= 1 px): stops KLT drift from accumulating
  detect_scale: 2         # [-] 1 = detect at full resolution, 2 = half resolution (3x faster; corners refined at full resolution)
  predict: true           # constant-velocity prediction as KLT initial flow
  ransac_min_tracks: 12   # [count] RANSAC is skipped below this many tracked pairs

output:
  mcap: true              # write RUN/vio.mcap (ROS2 messages for Foxglove)
  progress: true          # progress bar
