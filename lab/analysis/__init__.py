"""Analysis above the controllers: the recoverability bound, analytic references,
robustness statistics, the human-recording fit.
"""
