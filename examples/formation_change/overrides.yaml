# On top of the paper lab: its first four robots, on their row at y = 0.6 m.
robots:
  - {id: 1, marker_id: 1, link: /tmp/nsblab-links/paper/robot-1, start: {x: 0.50, y: 0.60, theta: 1.5708}}
  - {id: 2, marker_id: 2, link: /tmp/nsblab-links/paper/robot-2, start: {x: 0.65, y: 0.60, theta: 1.5708}}
  - {id: 3, marker_id: 3, link: /tmp/nsblab-links/paper/robot-3, start: {x: 0.80, y: 0.60, theta: 1.5708}}
  - {id: 4, marker_id: 4, link: /tmp/nsblab-links/paper/robot-4, start: {x: 0.95, y: 0.60, theta: 1.5708}}
