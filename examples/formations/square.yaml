# The square of issue 3: a 4-cycle is not bearing rigid in the plane.
dimension: 2
positions: [[0, 0], [1, 0], [1, 1], [0, 1]]
edges: [[0, 1], [1, 2], [2, 3], [3, 0]]
