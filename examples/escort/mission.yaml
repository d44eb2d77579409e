# The paper's escort (Arrichiello et al., §IV) as a mission: the team entraps the still target,
# escorts it to its waypoint at 2 cm/s, and is done once the target has arrived and is entrapped
# again. A move request in the last phase begins a new leg (on_move: entrapping).
target_start: {x: 0.80, y: 1.10}
waypoints: [{x: 0.76, y: 0.70}]
target_speed_m_s: 0.02
duration_s: 60
on_move: entrapping
phases:
  - name: entrapping
    target: still
    until: entrapped
  - name: escorting
    target: route
    until: {all: [arrived, entrapped]}
  - name: done
    target: still
    until: never
