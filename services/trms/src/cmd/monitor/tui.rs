//! The terminal UI: four views (charts, latency, health, episodes) over one snapshot, drawn
//! ten times a second. Keys: `q` quit, `p` pause, `tab` next view, `?` help.
//!
//! The terminal is restored on every way out: a normal quit, an error (the guard's drop),
//! a panic (ratatui's hook restores before the message), SIGINT/SIGTERM (a flag the loop
//! checks). Only SIGKILL leaves it raw (`reset` repairs it).

use super::feed::Feed;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{
    Axis, Block, Borders, Cell, Chart, Clear, Dataset, GraphType, Paragraph, Row, Table, Tabs,
};
use ratatui::Frame;
use std::time::{Duration, Instant};
use trms_contract::monitor::{Snapshot, Stage};
use trms_watch::chart::ChartPoint;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum View {
    Charts,
    Latency,
    Health,
    Episodes,
}

impl View {
    const ALL: [View; 4] = [View::Charts, View::Latency, View::Health, View::Episodes];
    fn title(self) -> &'static str {
        match self {
            View::Charts => "Charts",
            View::Latency => "Latency",
            View::Health => "Health",
            View::Episodes => "Safe state",
        }
    }
    fn next(self) -> View {
        let i = View::ALL.iter().position(|v| *v == self).unwrap_or(0);
        View::ALL[(i + 1) % View::ALL.len()]
    }
}

/// What the screen shows (frozen while paused).
struct Shown {
    snap: Option<Snapshot>,
    points: Vec<ChartPoint>,
    span_s: f64,
    age: Option<(f64, f64, f64)>,
}

struct App {
    view: View,
    paused: bool,
    help: bool,
    source: String,
    shown: Shown,
}

/// Restores the terminal when dropped (every path out of [`run`]).
struct Restore;

impl Drop for Restore {
    fn drop(&mut self) {
        ratatui::restore();
    }
}

/// A key's effect; false: quit.
fn key(app: &mut App, code: KeyCode, mods: KeyModifiers) -> bool {
    match code {
        KeyCode::Char('q') | KeyCode::Esc => return false,
        KeyCode::Char('c') if mods.contains(KeyModifiers::CONTROL) => return false,
        KeyCode::Char('p') | KeyCode::Char(' ') => app.paused = !app.paused,
        KeyCode::Tab | KeyCode::Right => app.view = app.view.next(),
        KeyCode::BackTab | KeyCode::Left => {
            for _ in 0..View::ALL.len() - 1 {
                app.view = app.view.next();
            }
        }
        KeyCode::Char('?') | KeyCode::Char('h') => app.help = !app.help,
        KeyCode::Char(c @ '1'..='4') => app.view = View::ALL[(c as u8 - b'1') as usize],
        _ => {}
    }
    true
}

pub fn run(feed: &mut Feed) -> anyhow::Result<()> {
    let stop = trms_runtime::service::stop_flag();
    trms_runtime::service::hangup_stops(&stop);
    let mut term = ratatui::try_init()?;
    let _restore = Restore;
    let mut app = App {
        view: View::Charts,
        paused: false,
        help: false,
        source: feed.source(),
        shown: Shown {
            snap: None,
            points: Vec::new(),
            span_s: feed.chart().span_s(),
            age: None,
        },
    };
    let mut next_draw = Instant::now();
    while !trms_runtime::service::stopped(&stop) {
        // Samples keep being drained while paused: the monitor's own buffers never fill.
        feed.poll(Duration::ZERO)?;
        if Instant::now() >= next_draw {
            next_draw = Instant::now() + Duration::from_millis(100);
            if !app.paused {
                app.source = feed.source();
                app.shown.snap = feed.snapshot();
                app.shown.points = feed.chart().points().copied().collect();
                app.shown.age = feed.remote_age_ms();
            }
            term.draw(|f| draw(f, &app))?;
        }
        if event::poll(Duration::from_millis(20))? {
            if let Event::Key(k) = event::read()? {
                if k.kind != KeyEventKind::Release && !key(&mut app, k.code, k.modifiers) {
                    break;
                }
                next_draw = Instant::now();
            }
        }
    }
    Ok(())
}

fn draw(f: &mut Frame, app: &App) {
    let [top, tabs, body, bottom] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Min(3),
        Constraint::Length(1),
    ])
    .areas(f.area());
    f.render_widget(Paragraph::new(status(app)), top);
    let titles: Vec<String> = View::ALL
        .iter()
        .enumerate()
        .map(|(i, v)| format!("{} {}", i + 1, v.title()))
        .collect();
    let sel = View::ALL.iter().position(|v| *v == app.view).unwrap_or(0);
    f.render_widget(
        Tabs::new(titles)
            .select(sel)
            .highlight_style(Style::default().add_modifier(Modifier::REVERSED)),
        tabs,
    );
    match &app.shown.snap {
        None => f.render_widget(
            Paragraph::new("waiting for the stack's first samples ...")
                .block(Block::default().borders(Borders::ALL)),
            body,
        ),
        Some(s) => match app.view {
            View::Charts => charts(f, body, &app.shown),
            View::Latency => latency(f, body, s, app.shown.age),
            View::Health => health(f, body, s),
            View::Episodes => episodes(f, body, s),
        },
    }
    f.render_widget(
        Paragraph::new("q quit   p pause   tab next view   1-4 view   ? help")
            .style(Style::default().fg(Color::DarkGray)),
        bottom,
    );
    if app.help {
        help(f, f.area());
    }
}

fn status(app: &App) -> Line<'static> {
    let Some(s) = &app.shown.snap else {
        return Line::from(format!("trms monitor: {}", app.source));
    };
    let (state, style) = if s.ended {
        ("ENDED".to_string(), Style::default().fg(Color::Yellow))
    } else if s.safe_state {
        (
            "SAFE STATE".to_string(),
            Style::default().fg(Color::White).bg(Color::Red),
        )
    } else {
        ("running".to_string(), Style::default().fg(Color::Green))
    };
    let mut spans = vec![
        Span::raw(format!(
            "{}  tick {}  t {:.2} s  ",
            s.instance, s.tick, s.t_s
        )),
        Span::styled(state, style),
        Span::raw(format!("  [{}]", app.source)),
    ];
    if app.paused {
        spans.push(Span::styled(
            "  PAUSED",
            Style::default().add_modifier(Modifier::REVERSED),
        ));
    }
    Line::from(spans)
}

fn help(f: &mut Frame, area: Rect) {
    let w = 52.min(area.width);
    let h = 11.min(area.height);
    let r = Rect::new(
        area.x + (area.width - w) / 2,
        area.y + (area.height - h) / 2,
        w,
        h,
    );
    let text = vec![
        Line::from("q, Esc     quit"),
        Line::from("p, space   pause / resume the display"),
        Line::from("tab, ->    next view (shift-tab, <-: previous)"),
        Line::from("1 2 3 4    charts, latency, health, safe state"),
        Line::from("?          this help"),
        Line::from(""),
        Line::from("The monitor only reads: it never slows the loop."),
    ];
    f.render_widget(Clear, r);
    f.render_widget(
        Paragraph::new(text).block(Block::default().borders(Borders::ALL).title(" help ")),
        r,
    );
}

/// A named, coloured series of (t, value) points.
type Series<'a> = (&'a str, &'a [(f64, f64)], Color);

/// One chart of two series over the window.
fn series_chart<'a>(
    title: &'a str,
    data: [Series<'a>; 2],
    x: [f64; 2],
    unit: &'a str,
) -> Chart<'a> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, d, _) in &data {
        for (_, y) in d.iter() {
            lo = lo.min(*y);
            hi = hi.max(*y);
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        (lo, hi) = (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let (lo, hi) = (lo - pad, hi + pad);
    let sets = data
        .into_iter()
        .map(|(name, d, c)| {
            Dataset::default()
                .name(name)
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::default().fg(c))
                .data(d)
        })
        .collect();
    Chart::new(sets)
        .block(Block::default().borders(Borders::ALL).title(title))
        .x_axis(
            Axis::default()
                .bounds(x)
                .labels([format!("{:.1}", x[0]), format!("{:.1} s", x[1])]),
        )
        .y_axis(
            Axis::default()
                .bounds([lo, hi])
                .labels([format!("{lo:.2}"), format!("{hi:.2} {unit}")]),
        )
}

fn charts(f: &mut Frame, area: Rect, shown: &Shown) {
    let pts = &shown.points;
    let col = |g: fn(&ChartPoint) -> f64| -> Vec<(f64, f64)> {
        pts.iter().map(|p| (p.t_s, g(p))).collect()
    };
    let yaw = col(|p| p.angle[0]);
    let yaw_ref = col(|p| p.reference[0]);
    let pitch = col(|p| p.angle[1]);
    let pitch_ref = col(|p| p.reference[1]);
    let duty_h = col(|p| p.applied_duty[0]);
    let duty_v = col(|p| p.applied_duty[1]);
    let t1 = pts.last().map_or(shown.span_s, |p| p.t_s);
    let x = [(t1 - shown.span_s).max(0.0), t1.max(1e-3)];
    let [a, b, c] = Layout::vertical([Constraint::Ratio(1, 3); 3]).areas(area);
    f.render_widget(
        series_chart(
            " yaw (rad) ",
            [
                ("yaw", &yaw, Color::Cyan),
                ("yaw ref", &yaw_ref, Color::Yellow),
            ],
            x,
            "rad",
        ),
        a,
    );
    f.render_widget(
        series_chart(
            " pitch (rad) ",
            [
                ("pitch", &pitch, Color::Cyan),
                ("pitch ref", &pitch_ref, Color::Yellow),
            ],
            x,
            "rad",
        ),
        b,
    );
    f.render_widget(
        series_chart(
            " duty applied ",
            [
                ("duty h (tail)", &duty_h, Color::Magenta),
                ("duty v (main)", &duty_v, Color::Green),
            ],
            x,
            "",
        ),
        c,
    );
}

fn latency(f: &mut Frame, area: Rect, s: &Snapshot, age: Option<(f64, f64, f64)>) {
    let l = &s.latency_us;
    let header = Row::new(
        [
            "stage (us)",
            "p50",
            "p99",
            "max",
            "over",
            "| since start p50",
            "p99",
            "max",
            "over",
            "budget",
        ]
        .map(Cell::from),
    )
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows = Stage::ALL.iter().map(|st| {
        let x = l.get(*st);
        let ss = &x.since_start;
        Row::new(vec![
            Cell::from(st.name()),
            Cell::from(format!("{:.1}", x.p50)),
            Cell::from(format!("{:.1}", x.p99)),
            Cell::from(format!("{:.1}", x.max)),
            Cell::from(x.over_budget.to_string()),
            Cell::from(format!("| {:.1}", ss.p50)),
            Cell::from(format!("{:.1}", ss.p99)),
            Cell::from(format!("{:.1}", ss.max)),
            Cell::from(ss.over_budget.to_string()),
            Cell::from(format!("{:.0}", x.budget_us)),
        ])
    });
    let widths = [
        Constraint::Length(24),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(6),
        Constraint::Length(18),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(6),
        Constraint::Length(7),
    ];
    let [t, n] = Layout::vertical([
        Constraint::Length(Stage::ALL.len() as u16 + 3),
        Constraint::Min(1),
    ])
    .areas(area);
    f.render_widget(
        Table::new(rows, widths).header(header).block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" latency: last {:.0} s | since start ", l.window_s)),
        ),
        t,
    );
    let mut notes = vec![
        Line::from(format!(
            "deadline misses (the plant's e2e budget, its own count): {}",
            s.deadline_misses
        )),
        Line::from(format!(
            "not seen by this monitor: {} measurements, {} estimates, {} commands",
            s.not_seen.measurement, s.not_seen.estimate, s.not_seen.command
        )),
        Line::from(
            "e2e: schedule to command taken by the plant; chain: to command publish; \
             hops: publish to publish less compute",
        ),
    ];
    if let Some((last, p50, p99)) = age {
        notes.push(Line::from(format!(
            "snapshot age at this display: {last:.1} ms (p50 {p50:.1}, p99 {p99:.1} ms)"
        )));
    }
    f.render_widget(Paragraph::new(notes), n);
}

fn health(f: &mut Frame, area: Rect, s: &Snapshot) {
    let header = Row::new(
        [
            "service",
            "alive",
            "pid",
            "last seq",
            "processed",
            "missing",
            "deadline",
            "restarts",
            "report age",
        ]
        .map(Cell::from),
    )
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows = s.services.iter().map(|(id, h)| {
        let alive = if h.alive {
            Cell::from("yes").style(Style::default().fg(Color::Green))
        } else {
            Cell::from("NO").style(Style::default().fg(Color::White).bg(Color::Red))
        };
        let opt = |x: Option<String>| x.unwrap_or_else(|| "-".into());
        Row::new(vec![
            Cell::from(id.name()),
            alive,
            Cell::from(opt(h.pid.map(|p| p.to_string()))),
            Cell::from(opt(h.last_seq.map(|p| p.to_string()))),
            Cell::from(h.processed.to_string()),
            Cell::from(h.missing.to_string()),
            Cell::from(h.deadline_misses.to_string()),
            Cell::from(h.restarts.to_string()),
            Cell::from(opt(h.report_age_ms.map(|a| format!("{:.0} ms", a)))),
        ])
    });
    let widths = [
        Constraint::Length(11),
        Constraint::Length(6),
        Constraint::Length(9),
        Constraint::Length(10),
        Constraint::Length(10),
        Constraint::Length(8),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(11),
    ];
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::default().borders(Borders::ALL).title(" health ")),
        area,
    );
}

fn episodes(f: &mut Frame, area: Rect, s: &Snapshot) {
    let [head, t] = Layout::vertical([Constraint::Length(3), Constraint::Min(1)]).areas(area);
    let (text, style) = if s.safe_state {
        let e = s.episodes.last();
        (
            format!(
                "SAFE STATE since tick {} ({}), {:.0} ms",
                e.map_or(0, |e| e.from_tick),
                e.map_or("", |e| e.cause.name()),
                e.map_or(0, |e| e.ticks(s.tick)) as f64 * s.dt_s * 1e3
            ),
            Style::default().fg(Color::White).bg(Color::Red),
        )
    } else {
        (
            "following the controller".to_string(),
            Style::default().fg(Color::Green),
        )
    };
    f.render_widget(
        Paragraph::new(Line::from(Span::styled(text, style))).block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" safe state: {} episodes seen ", s.episodes_total)),
        ),
        head,
    );
    let header = Row::new(
        [
            "cause",
            "from tick",
            "safe at",
            "back at",
            "length",
            "commands missing",
        ]
        .map(Cell::from),
    )
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows = s.episodes.iter().rev().map(|e| {
        Row::new(vec![
            Cell::from(e.cause.name()),
            Cell::from(e.from_tick.to_string()),
            Cell::from(e.safe_tick.to_string()),
            Cell::from(e.back_tick.map_or("(now)".into(), |b| b.to_string())),
            Cell::from(format!("{:.0} ms", e.ticks(s.tick) as f64 * s.dt_s * 1e3)),
            Cell::from(e.missing_commands.to_string()),
        ])
    });
    let widths = [
        Constraint::Length(22),
        Constraint::Length(10),
        Constraint::Length(10),
        Constraint::Length(10),
        Constraint::Length(9),
        Constraint::Length(17),
    ];
    f.render_widget(
        Table::new(rows, widths).header(header).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" episodes, newest first "),
        ),
        t,
    );
}
