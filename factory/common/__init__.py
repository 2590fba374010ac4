"""Infrastructure every layer uses: atomic files, interruption, progress, settings declared once
(``settings``), resumable workflow stages (``stage``) and option files (``configfile``).

Imports nothing of the project outside factory.common (the standard library, numpy, CasADi for the
interrupt hooks).
"""
