# A real lab: six Khepera II robots bound with `rfcomm bind N <addr> 1`, two USB cameras, and
# the nodes joined through `nsblab router` on the control PC. Copy and edit for your lab.
lab: cassino
period_s: 0.07

robot_defaults:
  wheel_radius_m: 0.008
  half_axle_m: 0.0265
  delta_p_m: 0.0265
  v_max_m_s: 0.15

robots:
  - {id: 1, marker_id: 1, link: /dev/rfcomm0}
  - {id: 2, marker_id: 2, link: /dev/rfcomm1}
  - {id: 3, marker_id: 3, link: /dev/rfcomm2}
  - {id: 4, marker_id: 4, link: /dev/rfcomm3}
  - {id: 5, marker_id: 5, link: /dev/rfcomm4}
  - {id: 6, marker_id: 6, link: /dev/rfcomm5}

arena: {width_m: 1.6, height_m: 1.5}

cameras:
  - {id: left, source: /dev/video0, width: 1280, height: 960, calibration: calib/left.yaml}
  - {id: right, source: /dev/video2, width: 1280, height: 960, calibration: calib/right.yaml}

# A command takes effect L = actuation_delay_s after its frames' exposure; the controller
# steps on the state predicted for that instant. Choose L >= the largest cameras[].latency_s
# (exposure -> stamp; set it per camera) + the p99 of "capture -> driver" (bench/system.py);
# with USB cameras and Bluetooth 0.21 s or more.
controller:
  actuation_delay_s: 0.14
  compensation: predict

zenoh:
  mode: client
  connect: ["tcp/control-pc:7447"]
