"""About when the process started (``gnc_brax`` imports this first): a command's start-up is
counted from here (``run.driver.run_clock``)."""
import time

LAUNCHED_AT = time.time()
