"""Drake LeafSystems (and the maths they need) for bearing-only formations.

One family of systems per module; nothing here knows about scenarios, files
or the command line (that is `diagrams`).
"""
