"""The tool-point law of the paper (Fig. 5-6): redundancy resolution, valve feed-forward and PI,
the compensation reference, the velocity estimate, and the numpy oracle the tests hold it to.
Pure functions of SI floats; imports only hil.core.
"""
