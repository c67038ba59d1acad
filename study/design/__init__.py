"""The study's design: the counterbalanced schedule of methods and environments.

May import: `study.config`, `study.errors`.
"""
