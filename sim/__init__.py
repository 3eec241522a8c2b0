"""Training data from traffic simulation: Eclipse SUMO networks and traffic -> AV2 scenarios.

Needs the `sim` extra (eclipse-sumo, sumolib). `macformer generate` is the entry point.
"""
