# The paper's escort case (Arrichiello et al., §IV): six Khepera II robots, robot 6 deep inside
# the target's safety region at (0.80, 1.10) m, the others on a row parallel to the x-axis.
# Links point at the emulated lab: `nsblab emulate` makes a pseudo-terminal for each robot and
# links it at these paths, so the driver opens the same path it would open for /dev/rfcommN.
# (/tmp/nsblab-links, not /tmp/nsblab: Python started in /tmp would import that folder as an
# empty package named nsblab.) `nsblab demo` and Experiment runs put their links in the run folder.
lab: paper
period_s: 0.07

robot_defaults:
  wheel_radius_m: 0.008      # r = 8 mm
  half_axle_m: 0.0265        # b = 2.65 cm
  delta_p_m: 0.0265          # Δ_P / b = 1
  speed_unit_m_s: 0.008      # 1 pulse / 10 ms
  encoder_m_per_pulse: 0.00008
  wheel_speed_min_m_s: -0.15
  wheel_speed_max_m_s: 0.15  # the controller's wheel limits (the driver clamps to them)
  wheel_speed_physical_max_m_s: 1.016  # the robot's own: ±127 units (the world clamps here)
  v_max_m_s: 0.15            # v_max = 15 cm/s
  body_radius_m: 0.035
  marker_size_m: 0.04
  marker_height_m: 0.05

robots:
  - {id: 1, marker_id: 1, link: /tmp/nsblab-links/paper/robot-1, start: {x: 0.50, y: 0.60, theta: 1.5708}}
  - {id: 2, marker_id: 2, link: /tmp/nsblab-links/paper/robot-2, start: {x: 0.65, y: 0.60, theta: 1.5708}}
  - {id: 3, marker_id: 3, link: /tmp/nsblab-links/paper/robot-3, start: {x: 0.80, y: 0.60, theta: 1.5708}}
  - {id: 4, marker_id: 4, link: /tmp/nsblab-links/paper/robot-4, start: {x: 0.95, y: 0.60, theta: 1.5708}}
  - {id: 5, marker_id: 5, link: /tmp/nsblab-links/paper/robot-5, start: {x: 1.10, y: 0.60, theta: 1.5708}}
  - {id: 6, marker_id: 6, link: /tmp/nsblab-links/paper/robot-6, start: {x: 0.84, y: 1.03, theta: 0.0}}

arena:
  width_m: 1.6
  height_m: 1.5

target:
  radius_m: 0.04

# Two overhead cameras, rolled 90° so each image's long side spans the arena's 1.5 m, each
# covering a bit over half of its 1.6 m: every marker is fully seen by at least one camera
# anywhere in the arena and by both in the middle band x ≈ 0.48…1.12 m. A 4 cm marker is ~32 px
# wide. The mounts are slightly tilted and rolled, as real ones are; calibration absorbs that.
# The virtual cameras are honest ones: an RGGB sensor with shot and read noise, gamma 2.2, JPEG
# 90, 16 ms exposure (moving robots smear) and blur σ 0.9 px in linear light (a real focus);
# they are not synchronised (capture_offset_s: the localizer brings both views to the later
# stamp).
cameras:
  - id: left
    source: sim://left
    width: 1280
    height: 960
    period_s: 0.07
    fov_deg: 70
    mount: {x: 0.55, y: 0.75, z: 1.18, look_at: {x: 0.565, y: 0.745}, roll_rad: 1.5708}
    blur_px: 0.9
    sensor: {}
  - id: right
    source: sim://right
    width: 1280
    height: 960
    period_s: 0.07
    fov_deg: 70
    mount: {x: 1.05, y: 0.75, z: 1.18, look_at: {x: 1.04, y: 0.758}, roll_rad: 1.5608}
    capture_offset_s: 0.023  # free-running: its frames come 23 ms after the left's
    blur_px: 0.9
    sensor: {}

vision:
  aruco_dictionary: DICT_4X4_50
  corner_refinement: edges
  missing_after_frames: 3

controller:
  tasks:                     # priority order, highest first
    - {type: obstacle_avoidance, gain: 1.0, safety_distance_m: 0.20}   # Λ_o = 1, d = 20 cm
    - {type: circumference, gain: 0.5}                                 # Λ_s = 0.5
    - {type: centroid, gain: 2.0}                                      # Λ_c = 2
    - {type: polygon, gain: 3.0}                                       # Λ_p = 3
  projection: nested
  saturation: {method: sequential, space: operational}
  radius_m: 0.30
  actuation_delay_s: 0.21    # L: three periods; capture → driver p99 ≈ 0.2 s on a busy 2-core PC
  compensation: predict      # step on the state predicted at capture + L

mission: {file: missions/paper-escort.yaml}   # the escort's phases, as a mission file

zenoh:
  mode: peer
  listen: []
  connect: []
  multicast_scouting: false
