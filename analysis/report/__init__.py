"""One run's report: what is read for it, its figures and its HTML page.

``summary`` reads what the page shows in one consistent snapshot, ``plots`` draws the
figures with matplotlib's Agg canvas, ``html_parts`` are the building blocks of every
page (the paper's page in ``analysis.paper`` uses them too), ``run_report`` writes it.
"""
