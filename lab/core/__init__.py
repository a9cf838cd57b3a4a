"""The physics core: parameters, the paper's data (one reader), model builders and their
registry, disturbances, failure criteria. Imports nothing else of the lab.
"""
