"""zenoh's refusal log lines are counted by kind; its own checks at a token's declaration are not."""

from __future__ import annotations

from factory.queue.refusals import classify


def test_a_token_declaration_check_is_not_a_refusal_but_a_spy_is() -> None:
    own = (b"WARN zenoh::net::routing::interceptor::access_control: Username(worker) is unauthorized to "
           b"Liveliness Query (ingress) on factory/v1/small/alive/simulate/host-1")
    sub = own.replace(b"Liveliness Query", b"Declare Liveliness Subscriber")
    spy = own.replace(b"alive/simulate/host-1", b"alive/**")
    one = own.replace(b"Liveliness Query", b"Put")
    assert classify(own) is None and classify(sub) is None
    assert classify(spy) == ("acl_denied_liveliness_query_alive", "user worker Liveliness Query (ingress) on factory/v1/small/alive/**")
    assert classify(one)[0] == "acl_denied_put_alive"
