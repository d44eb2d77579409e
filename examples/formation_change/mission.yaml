# A formation change while moving: four robots line up around the still target, then take a
# wedge that points where the target goes (frame: motion) and escort it down the arena.
target_start: {x: 0.80, y: 1.10}
waypoints: [{x: 0.80, y: 0.40}]
target_speed_m_s: 0.02
duration_s: 90
phases:
  - name: line
    target: still
    tasks:
      - {type: obstacle_avoidance, safety_distance_m: 0.12}
      - {type: formation, shape: line, spacing_m: 0.3}
      - {type: centroid}
    until: {errors_below: {formation: 0.01}, for_s: 1}
  - name: wedge
    target: route
    tasks:
      - {type: obstacle_avoidance, safety_distance_m: 0.12}
      - {type: formation, shape: wedge, spacing_m: 0.3, frame: motion}
      - {type: centroid}
    until: arrived
  - name: hold
    target: still
    until: never
    tasks:
      - {type: obstacle_avoidance, safety_distance_m: 0.12}
      - {type: formation, shape: wedge, spacing_m: 0.3, frame: motion}
      - {type: centroid}
