"""What people run: the command line and the tools around the daemon (simulate, replay, report,
bench, the paper's reproduction). Nothing on the cycle's path imports from here."""
