"""Results of closed-loop evaluation: ``evaluate``'s resumable results file (``file``) and its run (``evaluation``),
the success statistics with Wilson intervals and the LIBERO-PRO table (``summary``), the paired comparison of two
files (``compare``) and the success chart (``chart``). Above ``sim/``: they read its suite table and protocol."""
