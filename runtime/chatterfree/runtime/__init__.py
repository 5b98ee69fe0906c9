"""The runtime shared by every role and every process loop: the role shape and its one loop,
the inputs it declares, role start-up and the run config, exit codes, the stop flag, and the
role kit (the base of the roles that follow the world's clock, the held-until-vouched buffer,
the intrusion counter, tick guards, rejection counts)."""
