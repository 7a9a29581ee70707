"""The evaluation suite behind ``sanm-companion eval`` (see docs/eval.md).

* ``suite``: suite files (``configs/suites/*.toml``) -> :class:`~sanm_companion.eval.suite.Suite`;
* ``variants``: controller variant names -> control law + settings transform;
* ``runner``: jobs, parallel worker processes, the progress bar;
* ``loop``: the recording closed loop (time series, state noise, weight norms);
* ``convergence``: the ``alpha e^(-beta t) + epsilon`` envelope fit;
* ``report``: results.json, results.md, charts;
* ``cli``: the subcommand.
"""
