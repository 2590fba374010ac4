"""Infrastructure every layer of the factory uses: atomic files, interruption, progress.

Imports nothing of the project (numpy and the standard library only).
"""
