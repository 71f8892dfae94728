"""Online rendering (issue 11 items 4-5): :mod:`pipeline.serve.engine` renders a request from a
warm Mitsuba scene that the project's faces share (prepared in the background at start-up),
:mod:`pipeline.serve.server` serves it over local HTTP (``facestim serve``,
the explorer page in ``static/``), :mod:`pipeline.serve.client` is the client for experiment
code, :mod:`pipeline.serve.recipes` saves a recipe as a preset or a design row."""
