"""dwmp_data: everything that produces, stores and reads G1 obstacle-traversal episodes.

Imports run one way: ``cli -> dwmp_models -> dwmp_data``; nothing here imports the others.
"""
