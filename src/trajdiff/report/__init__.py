"""The report step: the tables in; reports/report.md, its claims and figures, and the README's headline block out."""

from trajdiff import lazy_api

__getattr__ = lazy_api(
    __name__,
    {
        "render_markdown": "document",  # the report's text
        "markdown_trained": "claims",  # the paper's claims (a)-(d), the trained arms
        "sampling_claims": "beyond_paper",  # claims (e)-(g): projection, guidance, the baselines
        "load_table3": "table3",
        "diagnostics_section": "term_diagnostics",
        "with_headline": "headline",  # the README's tables
    },
)
