"""dwmp_models: the dual world model (Koopman + DepthDreamer), baselines and the student.

Imports run one way: ``cli -> dwmp_models -> dwmp_data``.
"""
