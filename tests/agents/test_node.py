"""The lockstep engine over the in-memory transport: what each agent may read and use."""

import numpy as np
import pytest

from agents.controller import Agent
from agents.node import AgentNode
from coop.scenario.scenarios import ScenarioOptions, agent_config, build_scenario
from coop.wire import keys
from coop.wire.messages import Estimate
from coop.wire.transport import InMemoryTransport
from physics_server.node import ServerNode


@pytest.fixture(scope="module")
def scenario():
    return build_scenario(ScenarioOptions(scenario="case2", seconds=0.01))


class RecordingTransport(InMemoryTransport):
    def __init__(self):
        super().__init__()
        self.subscribed: list[str] = []

    def subscribe(self, key, lockstep=False):
        self.subscribed.append(key)
        return super().subscribe(key, lockstep)


def test_an_agent_subscribes_to_its_sensing_and_its_neighbours_steps_only(scenario):
    transport = RecordingTransport()
    node = AgentNode(Agent(agent_config(scenario, 1)), transport, "t")
    expected = {keys.sensing_key("t", 1)} | {keys.step_key("t", j) for j in (2, 4)}
    assert set(transport.subscribed) == expected
    assert node.neighbours == (2, 4)


def test_forged_and_non_neighbour_estimates_are_dropped_and_counted(scenario):
    transport = InMemoryTransport()
    node = AgentNode(Agent(agent_config(scenario, 1)), transport, "t")
    n = scenario.n * 6
    forged = Estimate(
        sender=3, step=-1, x_hat=np.full(n, 1e6), zeta_hat=np.zeros(6), zeta_hat_dot=np.zeros(6)
    )
    # agent 3 is not a neighbour of 1; it publishes on neighbour 2's key, claiming to be 3
    transport.publish(keys.step_key("t", 2), forged.encode())
    transport.publish(keys.step_key("t", 2), b"not msgpack")
    assert not node.has_priors()
    assert node.dropped == {"sender": 1, "undecodable": 1}


def test_agents_use_their_neighbours_estimates_of_the_previous_step(scenario):
    """Stepping the agents in any order gives the same result: at step k each uses what its
    neighbours published at step k-1."""
    results = []
    for order in ((1, 2, 3, 4), (4, 3, 2, 1)):
        transport = InMemoryTransport()
        server = ServerNode(scenario, transport, "t")
        nodes = {i: AgentNode(Agent(agent_config(scenario, i)), transport, "t") for i in server.ids}
        for i in order:
            nodes[i].announce()
        for _ in range(5):
            server.publish_sensing()
            for i in order:
                assert nodes[i].poll() == 1
            assert server.try_advance()
        results.append(b"".join(nodes[i].agent.state_bytes() for i in server.ids))
    assert results[0] == results[1]


def test_an_agent_waits_for_every_neighbour(scenario):
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "t")
    nodes = {i: AgentNode(Agent(agent_config(scenario, i)), transport, "t") for i in server.ids}
    for i in (1, 2, 3):  # agent 4 has not announced its priors
        nodes[i].announce()
    server.publish_sensing()
    assert nodes[1].poll() == 0  # 4 is a neighbour of 1: waits
    assert nodes[2].poll() == 1  # 2's neighbours are 1 and 3
    assert not server.try_advance() and set(server.missing()) == {1, 3, 4}
