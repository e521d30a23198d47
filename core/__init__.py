"""The code every other part imports: the errors every part raises, whole-or-absent files, the pictures' drawing helpers, the one resize of a
colour frame, and the names of a training run's folder.

adapters/, model/ and every stage of pipeline/ import these; they import nothing of the product above them.
"""
