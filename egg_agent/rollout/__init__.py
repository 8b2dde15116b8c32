"""Rollouts in the sim: one episode scheme (:mod:`.episodes`), the in-env actors (:mod:`.actors`), the
scheduled env (:mod:`.env`), the safety guard (:mod:`.safety`), the collector loop (:mod:`.runner`), and
its two uses: demo collection (:mod:`.collect`) and closed-loop evaluation (:mod:`.evaluate`)."""
