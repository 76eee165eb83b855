# Semantic class table: class id -> name -> risk weight kappa (DESIGN.md section 2, paper eq. 3).
# kappa > 0 scales a Gaussian's clearance; smaller = more hazardous (kept further away).
# Read by semsafe_ros.mapping.semantics.ClassTable (semsafe label, the semantic labeler node).
#
# Confidence rule: a label held with confidence c in [0, 1] moves kappa toward the unknown
# class's value,
#     kappa(class, c) = kappa_unknown + w(c) * (kappa_class - kappa_unknown),
#     w(c) = clip((c - confidence_floor) / (1 - confidence_floor), 0, 1),
# so an unsure "person" is treated more like an unknown obstacle and an unsure "wall" less
# like a certain one. confidence_floor = 0 makes the rule linear; set it to chance level
# (1 / number of classes) to ignore confidence that carries no information.
unknown_id: 0
confidence_floor: 0.0
classes:
  - {id: 0, name: unknown,   kappa: 0.7}
  - {id: 1, name: wall,      kappa: 1.0, aliases: [walls, floor, ceiling, door, structure, room]}
  - {id: 2, name: furniture, kappa: 1.0, aliases: [sofa, couch, chair, table, desk, bed, cabinet,
                                                   shelf, bookshelf, plant, tv, lamp]}
  - {id: 3, name: person,    kappa: 0.3, aliases: [people, human, pedestrian]}
  - {id: 4, name: glass,     kappa: 0.4, aliases: [window, mirror, glass_door, glass door]}
  - {id: 5, name: stairs,    kappa: 0.35, aliases: [stair, staircase, steps]}
