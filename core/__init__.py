"""The ground floor: the errors every part raises, whole-or-absent files, and the pictures' drawing helpers.

adapters/, model/ and every stage of pipeline/ import these; they import nothing of the product above them.
"""
