# On top of the paper lab: five robots on the left of the arena, a disc obstacle of 12 cm radius
# between them and the meeting point (1.25, 0.75) m.
robots:
  - {id: 1, marker_id: 1, link: /tmp/nsblab-links/paper/robot-1, start: {x: 0.25, y: 0.30, theta: 0.0}}
  - {id: 2, marker_id: 2, link: /tmp/nsblab-links/paper/robot-2, start: {x: 0.25, y: 0.50, theta: 0.0}}
  - {id: 3, marker_id: 3, link: /tmp/nsblab-links/paper/robot-3, start: {x: 0.25, y: 0.70, theta: 0.0}}
  - {id: 4, marker_id: 4, link: /tmp/nsblab-links/paper/robot-4, start: {x: 0.25, y: 0.90, theta: 0.0}}
  - {id: 5, marker_id: 5, link: /tmp/nsblab-links/paper/robot-5, start: {x: 0.25, y: 1.10, theta: 0.0}}
arena:
  obstacles: [{x: 0.80, y: 0.75, radius_m: 0.12}]
