# Rendezvous at (1.25, 0.75) m with an obstacle in the way: the arena's edge first, then 15 cm
# from every other robot, the target and the obstacle's rim, then the meeting. Five robots kept
# 15 cm apart cannot gather closer than an error ‖p − p̄‖ of about 0.29 m (the rendezvous rows
# summed over the team), so the phase ends below 0.32 m held for 1 s, or after 60 s.
target_start: {x: 1.45, y: 1.35}   # out of the way: the target is not part of this experiment
duration_s: 60
phases:
  - name: meet
    tasks:
      - {type: boundary, shape: arena}
      - {type: obstacle_avoidance, gain: 3.0, safety_distance_m: 0.15}
      - {type: rendezvous, gain: 0.2, at: {x: 1.25, y: 0.75}}
    until: {any: [{errors_below: {rendezvous: 0.32}, for_s: 1}, {timeout_s: 60}]}
  - name: done
    tasks:
      - {type: boundary, shape: arena}
      - {type: obstacle_avoidance, gain: 3.0, safety_distance_m: 0.15}
    until: never
