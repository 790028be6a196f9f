"""The bus nodes: env (simulator), attacker-proxy, victim agent, monitor."""
