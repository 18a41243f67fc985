"""``invaders serve``: studies online. People play and judge in a web browser while the server
runs the emulator for each of them through the same :class:`collector.game.GameSession` and
:class:`collector.judging.JudgeSession` as the pygame windows, so every online game is the same
verified recording as a local one (docs/online-studies.md).

:mod:`collector.web.study` reads the study file and :mod:`collector.web.command` adds the
command's flags; neither imports the server stack (aiohttp, the optional extra ``web``), which
only :mod:`collector.web.server` and the modules it imports do.
"""
