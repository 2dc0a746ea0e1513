"""Studies made with drake-arm's public API: the paper's (:mod:`.paper_2020`) and its fault
study (:mod:`.fault_study`). The framework's own modules never import from here; the CLI's
``compare`` runs the paper's study.
"""
