"""``python -m clap_lightning compare``: two ``evaluate`` results files, paired episode by episode."""

from __future__ import annotations


def compare(a: str, b: str, quiet: bool = False) -> dict:
    """Pair the episodes of two results files by (suite, task, init state) and print per suite both success rates,
    the difference A − B with its 95 % interval (Agresti–Min) and McNemar's exact p-value; a warning names the
    protocol fields in which the two runs differ.

    Args:
        a: the first results file (``evaluate --output``).
        b: the second results file.
        quiet: print nothing; only return the comparison.

    Returns:
        The comparison (``clap_lightning.results.compare.compare_results``).
    """
    from clap_lightning.results.compare import compare_results, print_comparison

    comparison = compare_results(a, b)
    if not quiet:
        print_comparison(comparison)
    return comparison
