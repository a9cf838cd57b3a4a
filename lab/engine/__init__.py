"""The experiment engine: the study schema and loading, cases, executors, the search, the
store and the table.
"""
