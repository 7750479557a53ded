//! The broker creates every service of a run, sized from the scenario's real fan-out;
//! nodes only open them, so a wrong payload type or capacity fails at start-up.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use mlcd_agents::ipc::{events, Svc, Transport};
use mlcd_agents::{NodeKind, RunSpec, Topology};
use mlcd_common::formation::Formation;
use mlcd_common::naming::{topics, ServiceLimits};
use mlcd_common::scenario::Scenario;
use mlcd_common::wire::{AckMsg, AppliedMsg, ControlMsg, JetMsg, PlanMsg, TelemetryHeader, VehicleWire};

/// Spare subscribers/notifiers/listeners per service: room for a restarted node (issue 5)
/// and for introspection tools, at no cost (sparse shared memory).
pub const SPARE: usize = 2;

/// Telemetry samples the broker buffers (it may fall behind physics briefly in realtime).
pub const TELEMETRY_BUFFER: usize = 64;

/// The service limits of a run: the largest fan-out, the node count, the buffer.
pub fn limits(sc: &Scenario, f: &Formation, topo: &Topology, window: u64) -> ServiceLimits {
    let n = f.len();
    let buffer = sc.runtime.subscriber_buffer.max(window as usize + 1);
    ServiceLimits {
        // control has N + 2 subscribers; the biggest agent fan-out is far below.
        max_subscribers: (n + 2).max(topo.max_fan_out()).max(f.n_pl() + 1) + SPARE,
        max_publishers: 1 + SPARE,
        max_nodes: n + 3 + SPARE,
        max_listeners: n + 2 + SPARE,
        max_notifiers: n + 2 + SPARE,
        buffer,
        creation_timeout_s: sc.runtime.creation_timeout_s,
    }
}

/// Error of creating the run's services.
#[derive(Debug, thiserror::Error)]
#[error("unable to {what}: {reason}")]
pub struct ServiceError {
    what: String,
    reason: String,
}

/// Thread mode: an event service of ids 0 ..= [`events::MAX`] only, so a listener's drain at
/// each wake-up swaps 4 counters instead of iceoryx2's default 256 (`events::MAX`'s note).
/// Process mode keeps iceoryx2's default (its services and bytes unchanged).
fn event_ids<S: Transport>(
    b: iceoryx2::service::builder::event::Builder<S>,
) -> iceoryx2::service::builder::event::Builder<S> {
    if S::SHARED_PROCESS {
        b.event_id_max_value(events::MAX)
    } else {
        b
    }
}

fn err<E: std::fmt::Debug>(what: impl std::fmt::Display) -> impl FnOnce(E) -> ServiceError {
    let what = what.to_string();
    move |e| ServiceError { what, reason: format!("{e:?}") }
}

/// Every service of the run, held open by the broker, and the broker's own ports, on the
/// iceoryx2 service variant `S` of the run's nodes ([`Svc`] for processes and hosts,
/// [`mlcd_agents::ipc::LocalSvc`] in thread mode).
pub struct Services<S: Transport = Svc> {
    /// Agent desired-jet services (dense order).
    pub desired: Vec<publish_subscribe::PortFactory<S, JetMsg, ()>>,
    /// Agent wake-up events (dense order).
    pub agent_wake: Vec<event::PortFactory<S>>,
    /// The plan.
    pub plan: publish_subscribe::PortFactory<S, PlanMsg, ()>,
    /// Physics telemetry.
    pub telemetry: publish_subscribe::PortFactory<S, [VehicleWire], TelemetryHeader>,
    /// Acks.
    pub ack: publish_subscribe::PortFactory<S, AckMsg, ()>,
    /// Control messages.
    pub control: publish_subscribe::PortFactory<S, ControlMsg, ()>,
    /// Fault notices applied (node → broker).
    pub applied: publish_subscribe::PortFactory<S, AppliedMsg, ()>,
    /// Broker: applied-notice subscriber.
    pub applied_sub: Subscriber<S, AppliedMsg, ()>,
    /// Other events: planner, physics, broker wake-ups and control.
    pub events: Vec<event::PortFactory<S>>,
    /// Broker: plan subscriber.
    pub plan_sub: Subscriber<S, PlanMsg, ()>,
    /// Broker: telemetry subscriber.
    pub telemetry_sub: Subscriber<S, [VehicleWire], TelemetryHeader>,
    /// Broker: ack publisher.
    pub ack_pub: Publisher<S, AckMsg, ()>,
    /// Broker: notifies the planner of acks.
    pub planner_notify: Notifier<S>,
    /// Broker: control publisher.
    pub control_pub: Publisher<S, ControlMsg, ()>,
    /// Broker: wakes every node for a control message.
    pub control_notify: Notifier<S>,
    /// Broker: its wake-up listener (telemetry and readiness).
    pub wake: Listener<S>,
    /// Thread mode ([`Transport::SHARED_PROCESS`]): the doorbells of the agents' and
    /// physics' wake-ups (`mlcd_agents::bell`), registered under the run's id while the
    /// services live; `None` in process mode and across hosts.
    pub bells: Option<mlcd_agents::bell::Installed>,
}

impl<S: Transport> Services<S> {
    /// Creates every service of the run with the limits of `spec`.
    pub fn create(node: &Node<S>, spec: &RunSpec, f: &Formation, topo: &Topology) -> Result<Self, ServiceError> {
        let l = &spec.limits;
        let n = f.len();
        let buf = spec.scenario.runtime.subscriber_buffer.max(spec.window as usize + 1);
        let dead = EventId::new(events::NOTIFIER_DEAD);
        let mut desired = Vec::with_capacity(n);
        let mut agent_wake = Vec::with_capacity(n);
        for i in 0..n {
            let id = f.ids[i];
            // Followers + physics, and (bypass, issue 9) any descendant that may read it once
            // the agents between them died.
            let subs = topo.followers[i].len().max(topo.max_readers[i]) + 1 + SPARE;
            desired.push(
                node.service_builder(&topics::desired(id))
                    .publish_subscribe::<JetMsg>()
                    .max_publishers(1 + SPARE)
                    .max_subscribers(subs)
                    .max_nodes(subs + 2 + SPARE)
                    .subscriber_max_buffer_size(buf)
                    .subscriber_max_borrowed_samples(2)
                    .history_size(0)
                    .create()
                    .map_err(err(format_args!("create service {}", topics::desired(id).as_str())))?,
            );
            // Its wakers, or (bypass) any of its ancestors, and the planner.
            let notifiers = topo.wakers[i].len().max(topo.max_wakers[i] + 1) + SPARE;
            agent_wake.push(
                event_ids(node.service_builder(&topics::agent_wake(id)).event())
                    .max_listeners(1 + SPARE)
                    .max_notifiers(notifiers)
                    .max_nodes(notifiers + 2 + SPARE)
                    .notifier_dead_event(dead)
                    .create()
                    .map_err(err(format_args!("create event {}", topics::agent_wake(id).as_str())))?,
            );
        }
        let plan = node
            .service_builder(&topics::plan())
            .publish_subscribe::<PlanMsg>()
            .max_publishers(1 + SPARE)
            // The primary leaders and the broker, and (bypass) every agent below a dead one.
            .max_subscribers(n + 1 + SPARE)
            .max_nodes(n + 3 + SPARE)
            .subscriber_max_buffer_size(l.buffer.max(TELEMETRY_BUFFER))
            .subscriber_max_borrowed_samples(2)
            .create()
            .map_err(err("create the plan service"))?;
        let telemetry = node
            .service_builder(&topics::telemetry())
            .publish_subscribe::<[VehicleWire]>()
            .user_header::<TelemetryHeader>()
            .max_publishers(1 + SPARE)
            .max_subscribers(1 + SPARE)
            .max_nodes(2 + SPARE)
            .subscriber_max_buffer_size(TELEMETRY_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .create()
            .map_err(err("create the telemetry service"))?;
        let ack = node
            .service_builder(&topics::ack())
            .publish_subscribe::<AckMsg>()
            .max_publishers(1 + SPARE)
            // the planner, and (after faults) orphaned agents pacing themselves by the acks
            .max_subscribers(n + 1 + SPARE)
            .max_nodes(n + 2 + SPARE)
            .subscriber_max_buffer_size(l.buffer)
            .create()
            .map_err(err("create the ack service"))?;
        let control = node
            .service_builder(&topics::control())
            .publish_subscribe::<ControlMsg>()
            .max_publishers(1 + SPARE)
            .max_subscribers(n + 2 + SPARE)
            .max_nodes(n + 3 + SPARE)
            .subscriber_max_buffer_size(l.buffer)
            .create()
            .map_err(err("create the control service"))?;
        // Node → broker: fault notices applied (issue 10.1). Every node publishes (restarted
        // ones again), the broker alone subscribes.
        let applied = node
            .service_builder(&topics::applied())
            .publish_subscribe::<AppliedMsg>()
            .max_publishers(2 * (n + 2) + SPARE)
            .max_subscribers(1 + SPARE)
            .max_nodes(2 * (n + 2) + 1 + SPARE)
            // Thread mode: 4 answers per connection, safe overflow (issue 13: 4 (N + 2) per connection
            // was ≈ 85 % of thread mode's memory at 1 000 agents); process mode 4 (N + 2), since a
            // host's gateway carries many nodes' answers through one connection.
            .subscriber_max_buffer_size(mlcd_agents::ipc::applied_buffer::<S>(n))
            .enable_safe_overflow(true)
            .history_size(0)
            .create()
            .map_err(err("create the applied service"))?;
        let mut events_v = Vec::new();
        let mk = |name: ServiceName, listeners: usize, notifiers: usize| {
            event_ids(node.service_builder(&name).event())
                .max_listeners(listeners)
                .max_notifiers(notifiers)
                .max_nodes(listeners + notifiers + 1)
                .notifier_dead_event(dead)
                .create()
                .map_err(err(format_args!("create event {}", name.as_str())))
        };
        let control_ev = mk(topics::control(), n + 2 + SPARE, 1 + SPARE)?;
        let planner_wake = mk(topics::planner_wake(), 1 + SPARE, 1 + SPARE)?;
        // Leaves ring physics; after deaths (bypass) any agent may be a leaf.
        let physics_wake = mk(topics::physics_wake(), 1 + SPARE, n + SPARE)?;
        let broker_wake = mk(topics::broker_wake(), 1 + SPARE, n + 2 + SPARE)?;
        if spec.probe {
            events_v.push(mk(topics::probe(0), 1 + SPARE, 1 + SPARE)?);
        }

        let me = PortName::new(mlcd_common::naming::node_names::BROKER).map_err(err("name the broker's ports"))?;
        let plan_sub = plan
            .subscriber_builder()
            .buffer_size(TELEMETRY_BUFFER)
            .name(&me)
            .create()
            .map_err(err("subscribe to the plan"))?;
        let telemetry_sub = telemetry
            .subscriber_builder()
            .name(&me)
            .buffer_size(TELEMETRY_BUFFER)
            .create()
            .map_err(err("subscribe to telemetry"))?;
        let ack_pub = ack.publisher_builder().create().map_err(err("publish acks"))?;
        let applied_sub = applied
            .subscriber_builder()
            .name(&me)
            .buffer_size(mlcd_agents::ipc::applied_buffer::<S>(n))
            .create()
            .map_err(err("subscribe to applied notices"))?;
        let planner_notify = planner_wake.notifier_builder().create().map_err(err("notify the planner"))?;
        let control_pub = control.publisher_builder().create().map_err(err("publish control"))?;
        let control_notify = control_ev.notifier_builder().create().map_err(err("notify control"))?;
        let wake = broker_wake.listener_builder().create().map_err(err("listen to my wake-ups"))?;
        events_v.extend([control_ev, planner_wake, physics_wake, broker_wake]);
        // Thread mode: the agents' and physics' wake-ups are doorbells (issue 13, session 9).
        // Their iceoryx2 event services above stay (nobody listens to them in thread mode).
        let bells = if S::SHARED_PROCESS {
            let names: Vec<ServiceName> = f.ids.iter().map(|&id| topics::agent_wake(id)).collect();
            let physics = topics::physics_wake();
            let all = names.iter().chain(std::iter::once(&physics)).map(|n| n.as_str());
            Some(mlcd_agents::bell::install(&spec.namespace.run_id, all).map_err(err("install the doorbells"))?)
        } else {
            None
        };
        Ok(Self {
            desired,
            agent_wake,
            plan,
            telemetry,
            ack,
            control,
            applied,
            applied_sub,
            events: events_v,
            plan_sub,
            telemetry_sub,
            ack_pub,
            planner_notify,
            control_pub,
            control_notify,
            wake,
            bells,
        })
    }

    /// Number of nodes that have opened every port (each opens its control subscriber last).
    pub fn ready_nodes(&self) -> usize {
        self.control.dynamic_config().number_of_subscribers()
    }

    /// Sends a control message to every node and wakes them.
    pub fn send_control(&self, msg: ControlMsg) -> Result<(), ServiceError> {
        self.control_pub.send_copy(msg).map_err(err("send a control message"))?;
        self.control_notify
            .notify_with_custom_event_id(EventId::new(events::CONTROL))
            .map_err(err("notify control"))?;
        if S::SHARED_PROCESS {
            self.ring_every_node()?;
        }
        Ok(())
    }

    /// Thread mode's control wake-up ([`mlcd_agents::ipc::Transport::SHARED_PROCESS`]): the
    /// nodes have no control listener, so every node's own wake-up is rung with
    /// [`events::CONTROL`]: the agents' and physics' doorbells (an atomic `or` and an unpark
    /// each, issue 13 session 9: before, one iceoryx2 notifier created and closed per node,
    /// ≈ N socket duplications per control message), the planner through the broker's
    /// notifier, the probe (if any) through a notifier opened for the ring.
    fn ring_every_node(&self) -> Result<(), ServiceError> {
        let id = EventId::new(events::CONTROL);
        self.planner_notify.notify_with_custom_event_id(id).map_err(err("ring the planner"))?;
        if let Some(bells) = &self.bells {
            let physics = topics::physics_wake();
            for factory in self.agent_wake.iter().chain(self.events.iter().filter(|e| e.name() == &physics)) {
                if let Some(b) = bells.get(factory.name().as_str()) {
                    b.ring(events::CONTROL);
                }
            }
        }
        let probe = topics::probe(0);
        for factory in self.events.iter().filter(|e| e.name() == &probe) {
            let n = factory.notifier_builder().create().map_err(err(format_args!("ring {}", factory.name())))?;
            // A node that died has no listener left: nobody to ring, not an error.
            let _ = n.notify_with_custom_event_id(id);
        }
        Ok(())
    }

    /// Thread-mode fault injection: rings the wake-up of `kind`, so its thread reaches its
    /// crash point now rather than at its next input (the way the kernel delivers a SIGKILL
    /// at once): an agent's or physics' doorbell, the planner's or probe's iceoryx2 event. A
    /// node that has nothing to do on a wake-up just waits again.
    pub fn wake(&self, f: &Formation, kind: NodeKind) -> Result<(), ServiceError> {
        let factory = match kind {
            NodeKind::Agent(id) => f.index.get(&id).and_then(|&i| self.agent_wake.get(i)),
            NodeKind::Planner => return self.planner_notify.notify().map(|_| ()).map_err(err("wake the planner")),
            NodeKind::Physics => self.events.iter().find(|e| e.name() == &topics::physics_wake()),
            NodeKind::Probe => self.events.iter().find(|e| e.name() == &topics::probe(0)),
        };
        let Some(factory) = factory else { return Ok(()) };
        if let Some(b) = self.bells.as_ref().and_then(|bells| bells.get(factory.name().as_str())) {
            b.ring(events::DATA);
            return Ok(());
        }
        let n = factory.notifier_builder().create().map_err(err(format_args!("wake {}", kind.node_name())))?;
        n.notify_with_custom_event_id(EventId::new(events::DATA))
            .map_err(err(format_args!("wake {}", kind.node_name())))?;
        Ok(())
    }

    /// The service graph as iceoryx2 reports it: for every agent, the node names
    /// subscribed to its desired jet (the port names are the node names).
    pub fn graph(&self, f: &Formation) -> serde_json::Value {
        let mut out = serde_json::Map::new();
        for (i, svc) in self.desired.iter().enumerate() {
            let mut subs = Vec::new();
            svc.dynamic_config().list_subscribers(|d| {
                subs.push(d.subscriber_name.as_str().to_string());
                CallbackProgression::Continue
            });
            let mut pubs = 0usize;
            svc.dynamic_config().list_publishers(|_| {
                pubs += 1;
                CallbackProgression::Continue
            });
            subs.sort();
            out.insert(f.ids[i].to_string(), serde_json::json!({ "subscribers": subs, "publishers": pubs }));
        }
        let mut plan_subs = Vec::new();
        self.plan.dynamic_config().list_subscribers(|d| {
            plan_subs.push(d.subscriber_name.as_str().to_string());
            CallbackProgression::Continue
        });
        plan_subs.sort();
        serde_json::json!({ "desired": out, "plan": { "subscribers": plan_subs } })
    }
}
