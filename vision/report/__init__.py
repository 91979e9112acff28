"""The inspection report (``hfr/report.html``): one self-contained HTML page, written by the
backend pipeline at the end of every rover-hfr run (vision.backend.pipeline.finish_run)."""
