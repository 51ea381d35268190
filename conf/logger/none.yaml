# No logger (tests, evaluation): metrics still go to metrics.json and the console table.
