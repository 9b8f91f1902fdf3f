"""Online studies: ``python -m torchcoadapt.serve`` (docs/serve.md).

The participant's browser plays the task of ``play`` (static/); the server replays every trial
from the page's deflections and the noise seeds it issued (:mod:`.trial`), learns with the
package's one learning step (:mod:`.learner`), and commits each trial before acknowledging it
(:mod:`.store`). :mod:`.app` is the Starlette app, :mod:`.export` writes play's session.jsonl,
:mod:`.sim` drives simulated participants (the project's human models) as HTTP clients.
"""
