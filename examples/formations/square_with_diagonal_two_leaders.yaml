# Adding one diagonal makes the square infinitesimally bearing rigid; with
# two leaders the target formation is unique.
dimension: 2
positions: [[0, 0], [1, 0], [1, 1], [0, 1]]
edges: [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]]
leaders: [0, 1]
leader_positions: [[2, 3], [4, 3]]
