"""msg_bridge.bags in-process: round trips, interop with rosbags and mcap_ros2, bad input."""

from __future__ import annotations

import re
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from make_bad_files import chunk_of
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from root_topics import ENV_INFO_TOPIC, STEP_TOPIC
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as RosbagsWriter
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import Float64MultiArray, String

from msg_bridge.bags import BagWarning, Reader, Writer, env_info, read_steps, transitions
from msg_bridge.bags import metadata as bag_metadata
from msg_bridge.bags.metadata import qos_profile
from msg_bridge.bags.schema import DELIMITER, encode_float64_multiarray, encode_string, message_definition
from msg_bridge.codec import EnvInfo, StepBatch, encode_env_info, encode_step, step_array, step_columns_label
from msg_bridge.contract import ENV_INDEX
from msg_bridge.errors import BagError, InvalidMessage
from msg_bridge.message_types import message_class

FLOAT_ARRAY = 'std_msgs/msg/Float64MultiArray'
STRING = 'std_msgs/msg/String'
SHARE = Path(sys.prefix) / 'share' / 'std_msgs' / 'msg'
INFO = EnvInfo(env='hallway', num_envs=3, observation_size=1, num_actions=2)  # observations are positions


def step_batches(steps: int, num_envs: int = 3, episode_length: int = 5) -> list[StepBatch]:
    """Step batches like env_sim publishes: episodes of ``episode_length`` moves."""
    batches = []
    for t in range(steps):
        step = t % (episode_length + 1)
        episode = t // (episode_length + 1)
        action = np.full((num_envs, 1), np.nan) if step == 0 else np.full((num_envs, 1), float(t % 2))
        ended = step == episode_length
        batches.append(StepBatch(
            np.arange(num_envs), np.full(num_envs, episode), np.full(num_envs, step),
            np.full(num_envs, 0.0 if step == 0 else 1.0), np.full(num_envs, ended), np.zeros(num_envs, bool),
            action, np.arange(num_envs)[:, None] + 0.5 * t,
        ))
    return batches


def step_rows(steps: int, num_envs: int = 3, episode_length: int = 5) -> list[np.ndarray]:
    """The rows of ``step_batches``, as they travel."""
    return [step_array(batch) for batch in step_batches(steps, num_envs, episode_length)]


def write_bag(path: Path, batches: list[np.ndarray], **options) -> Path:
    label = step_columns_label(1, 1)
    with Writer(path, **options) as writer:
        writer.add_topic(ENV_INFO_TOPIC, STRING, [qos_profile(depth=1, durability='transient_local')])
        writer.add_topic(STEP_TOPIC, FLOAT_ARRAY, [qos_profile(depth=100)])
        writer.write(ENV_INFO_TOPIC, serialize_message(encode_env_info(INFO)), 1_000)
        for number, rows in enumerate(batches):
            writer.write(STEP_TOPIC, encode_float64_multiarray(rows, label), 2_000 + 1_000_000 * number)
    return path


def test_bag_schema_text_equals_the_msg_files():
    for name in ('String', 'Float64', 'Bool', 'Empty'):
        assert message_definition(f'std_msgs/msg/{name}') == (SHARE / f'{name}.msg').read_text()
    files = [(SHARE / f'{name}.msg').read_text() for name in ('Float64MultiArray', 'MultiArrayLayout',
                                                              'MultiArrayDimension')]
    expected = (files[0] + f'\n{DELIMITER}\nMSG: std_msgs/MultiArrayLayout\n' + files[1]
                + f'\n{DELIMITER}\nMSG: std_msgs/MultiArrayDimension\n' + files[2])
    assert message_definition(FLOAT_ARRAY) == expected


def test_bag_cdr_encoder_matches_rclpy():
    batch = step_batches(3)[1]
    message, rows = encode_step(batch), step_array(batch)
    ours = deserialize_message(encode_float64_multiarray(rows, step_columns_label(1, 1)), Float64MultiArray)
    assert ours.layout == message.layout  # and the data, a column of NaN (unknown) included
    assert np.array_equal(np.asarray(ours.data), np.asarray(message.data), equal_nan=True)
    assert deserialize_message(encode_string('héllo'), String).data == 'héllo'


@pytest.mark.parametrize('compression', ['none', 'zstd', 'lz4'])
@pytest.mark.parametrize('split', [{}, {'max_file_size': 5_000}, {'max_duration': 0.05}])
def test_bag_round_trip_keeps_order_times_and_bytes(tmp_path, compression, split):
    batches = step_rows(200)
    path = write_bag(tmp_path / 'run', batches, compression=compression, chunk_size=2_000, **split)
    meta = bag_metadata.load(path / 'metadata.yaml')
    assert meta.version == 9 and meta.message_count == 201 and meta.ros_distro == 'jazzy'
    assert (len(meta.files) > 1) == bool(split)
    assert [f.path for f in meta.files] == [f'run_{i}.mcap' for i in range(len(meta.files))]
    with Reader(path) as reader:
        messages = list(reader.messages())
        assert reader.topics[STEP_TOPIC].message_count == 200
    assert [m.log_time for m in messages] == [1_000] + [2_000 + 1_000_000 * i for i in range(200)]
    label = step_columns_label(1, 1)
    assert [m.data for m in messages[1:]] == [encode_float64_multiarray(rows, label) for rows in batches]
    steps = read_steps(path)
    np.testing.assert_array_equal(steps.rows, np.vstack(batches))
    assert steps.message_count == 200 and steps.action_size == 1
    assert env_info(path) == INFO


def test_bag_filters_by_topic_and_time(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(50), chunk_size=1_000)
    with Reader(path) as reader:
        window = list(reader.messages([STEP_TOPIC], start=2_000 + 10_000_000, end=2_000 + 20_000_000))
    assert [m.log_time for m in window] == [2_000 + 1_000_000 * i for i in range(10, 20)]
    assert {m.topic for m in window} == {STEP_TOPIC}
    steps = read_steps(path, start=2_000 + 10_000_000, end=2_000 + 20_000_000)
    np.testing.assert_array_equal(steps.rows, np.vstack(step_rows(50)[10:20]))


def test_bag_transitions_are_the_moves_step_rows_wrote(tmp_path):
    data = transitions(write_bag(tmp_path / 'run', step_rows(120)))
    # By hand from step_rows: move s (1-5) of episode e is batch t = 6e + s; env k moves
    # from position k + 0.5(t - 1) to k + 0.5t under action t % 2 for reward 1, ending at s = 5.
    expected = np.array([(k, t // 6, k + 0.5 * (t - 1), t % 2, 1.0, k + 0.5 * t, t % 6 == 5, 0.0)
                         for t in range(120) if t % 6 for k in range(3)])
    got = np.column_stack([data.env_index, data.episode, data.observation[:, 0], data.action[:, 0], data.reward,
                           data.next_observation[:, 0], data.terminated, data.truncated])
    order = np.lexsort((got[:, 5], got[:, 0]))
    np.testing.assert_array_equal(got[order], expected[np.lexsort((expected[:, 5], expected[:, 0]))])
    assert len(data) == 3 * 100 and data.terminated.sum() == 3 * 20  # 20 episodes of 5 moves in each of 3 envs


def test_bag_fast_path_reads_rclpy_serialized_steps(tmp_path):
    """Fast CDR leaves padding unset; the fast path must not depend on it."""
    batches = step_batches(30, num_envs=2)
    with Writer(tmp_path / 'run') as writer:
        writer.add_topic(STEP_TOPIC, FLOAT_ARRAY)
        for number, batch in enumerate(batches):
            writer.write(STEP_TOPIC, serialize_message(encode_step(batch)), 10 + number)
    np.testing.assert_array_equal(read_steps(tmp_path / 'run').rows, np.vstack([step_array(b) for b in batches]))


def test_bag_is_read_by_rosbags_anyreader(tmp_path):
    batches = step_rows(40)
    path = write_bag(tmp_path / 'run', batches, max_file_size=3_000, chunk_size=1_000)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([path], default_typestore=typestore) as reader:
        seen = [(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert [s[:2] for s in seen] == [(ENV_INFO_TOPIC, STRING)] + [(STEP_TOPIC, FLOAT_ARRAY)] * 40
    assert seen[0][3].data == encode_env_info(INFO).data
    for (_, _, _, message), rows in zip(seen[1:], batches):
        assert message.layout.dim[1].label == step_columns_label(1, 1)
        np.testing.assert_array_equal(message.data.reshape(rows.shape), rows)


def test_bag_is_decoded_by_mcap_ros2(tmp_path):
    batches = step_rows(20)
    path = write_bag(tmp_path / 'run', batches, compression='lz4')
    decoded = []
    with open(path / 'run_0.mcap', 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        assert 'rosbag2' in [m.name for m in reader.iter_metadata()]
        for _, channel, _, message in reader.iter_decoded_messages():
            decoded.append((channel.topic, message))
    assert decoded[0][1].data == encode_env_info(INFO).data
    for (_, message), rows in zip(decoded[1:], batches):
        np.testing.assert_array_equal(np.reshape(message.data, rows.shape), rows)


def test_bag_reads_a_bag_written_by_rosbags(tmp_path):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    message_type = typestore.types[FLOAT_ARRAY]
    layout, dimension = typestore.types['std_msgs/msg/MultiArrayLayout'], typestore.types[
        'std_msgs/msg/MultiArrayDimension']
    batches = step_rows(25)
    path = tmp_path / 'theirs'
    with RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(STEP_TOPIC, FLOAT_ARRAY, typestore=typestore)
        for number, rows in enumerate(batches):
            message = message_type(layout=layout(dim=[
                dimension(label='env', size=rows.shape[0], stride=rows.size),
                dimension(label=step_columns_label(1, 1), size=rows.shape[1], stride=rows.shape[1]),
            ], data_offset=0), data=rows.ravel())
            writer.write(connection, 50 + number, typestore.serialize_cdr(message, FLOAT_ARRAY))
    np.testing.assert_array_equal(read_steps(path).rows, np.vstack(batches))
    with Reader(path) as reader:
        values = [value for _, value in reader.decoded()]
        assert reader.metadata().topics[0].type == FLOAT_ARRAY
    np.testing.assert_array_equal(np.reshape(values[3].data, batches[3].shape), batches[3])


def test_bag_reads_humble_version_5_metadata(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(10))
    document = yaml.safe_load((path / 'metadata.yaml').read_text())
    info = document['rosbag2_bagfile_information']
    info['version'] = 5
    for key in ('custom_data', 'ros_distro'):
        info.pop(key)
    for topic in info['topics_with_message_count']:
        meta = topic['topic_metadata']
        meta.pop('type_description_hash')
        durable = 1 if meta['name'] == ENV_INFO_TOPIC else 2
        meta['offered_qos_profiles'] = (f'- history: 1\n  depth: 7\n  reliability: 1\n  durability: {durable}\n'
                                        '  liveliness: 1\n  avoid_ros_namespace_conventions: false\n')
    (path / 'metadata.yaml').write_text(yaml.safe_dump(document))
    with Reader(path) as reader:
        profile = reader.topics[ENV_INFO_TOPIC].offered_qos_profiles[0]
        assert reader.metadata().version == 5
    assert (profile['durability'], profile['reliability'], profile['depth']) == ('transient_local', 'reliable', 7)
    assert len(read_steps(path)) == 30


def test_bag_reads_a_bare_mcap_file(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(10))
    assert len(read_steps(path / 'run_0.mcap')) == 30
    with Reader(path / 'run_0.mcap') as reader:
        assert reader.topics[STEP_TOPIC].message_count == 10


def cut(path: Path, fraction: float) -> Path:
    """A copy of the bag's first file cut at ``fraction`` of its size, with no metadata.yaml."""
    target = path.parent / f'{path.name}-cut'
    target.mkdir()
    data = (path / f'{path.name}_0.mcap').read_bytes()
    (target / 'cut_0.mcap').write_bytes(data[:int(len(data) * fraction)])
    return target


def test_bag_cut_short_reads_to_the_last_complete_chunk(tmp_path):
    batches = step_rows(300)
    path = write_bag(tmp_path / 'run', batches, chunk_size=2_000)
    target = cut(path, 0.6)
    before = (target / 'cut_0.mcap').read_bytes()
    with pytest.warns(BagWarning) as caught:
        steps = read_steps(target)
    texts = ' '.join(str(w.message) for w in caught)
    assert 'cut: no metadata.yaml' in texts and 'cut_0.mcap: ends without a footer' in texts
    count = len(steps) // 3
    assert 100 < count < 300
    np.testing.assert_array_equal(steps.rows, np.vstack(batches[:count]))
    assert (target / 'cut_0.mcap').read_bytes() == before and sorted(target.iterdir()) == [target / 'cut_0.mcap']


def test_bag_bad_input_names_the_file(tmp_path):
    with pytest.raises(BagError, match='missing: no such bag'):
        Reader(tmp_path / 'missing').open()
    path = write_bag(tmp_path / 'run', step_rows(100), chunk_size=1_000, compression='lz4')
    with pytest.raises(BagError, match='exists'):
        Writer(path).open()
    with pytest.raises(BagError, match="compression 'xz'"):
        Writer(tmp_path / 'other', compression='xz')

    unknown = tmp_path / 'unknown'
    shutil.copytree(path, unknown)
    file = unknown / 'run_0.mcap'
    file.write_bytes(file.read_bytes().replace(b'\x03\x00\x00\x00lz4', b'\x03\x00\x00\x00zzz'))
    with pytest.warns(BagWarning, match=r"run_0\.mcap: chunk at byte \d+ uses compression 'zzz'.*; skipped"):
        assert len(read_steps(unknown)) == 0
    with pytest.raises(BagError, match=r"run_0\.mcap: chunk at byte \d+ uses compression 'zzz'"):
        read_steps(unknown, strict=True)

    corrupt = tmp_path / 'corrupt'
    shutil.copytree(path, corrupt)
    file = corrupt / 'run_0.mcap'
    chunk = chunk_of(file, 3)
    data = bytearray(file.read_bytes())
    data[chunk.data_start + 10:chunk.data_start + 30] = b'\xff' * 20
    file.write_bytes(bytes(data))
    with pytest.warns(BagWarning, match=r'run_0\.mcap: chunk at byte \d+ is corrupt'):
        assert 0 < len(read_steps(corrupt, validate=False)) < 300

    listed = tmp_path / 'listed'
    shutil.copytree(path, listed)
    (listed / 'run_0.mcap').rename(listed / 'other_0.mcap')
    with pytest.raises(BagError, match=r'metadata\.yaml: lists run_0\.mcap, which is not in'):
        Reader(listed).open()

    counted = tmp_path / 'counted'
    shutil.copytree(path, counted)
    text = (counted / 'metadata.yaml').read_text().replace('message_count: 101', 'message_count: 99')
    (counted / 'metadata.yaml').write_text(text)
    with pytest.warns(BagWarning, match=r'says 99 messages in run_0\.mcap, the file holds 101'):
        Reader(counted).open()


def test_bag_read_steps_refuses_a_topic_that_is_not_steps(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(5))
    with pytest.raises(BagError, match='no topic /rl/nothing'):
        read_steps(path, topic='/rl/nothing')
    with pytest.raises(BagError, match='not a step message|Float64MultiArray'):
        read_steps(path, topic=ENV_INFO_TOPIC)


def test_bag_writer_and_reader_refuse_the_wrong_state(tmp_path):
    path = write_bag(tmp_path / 'run', step_rows(3))
    writer = Writer(tmp_path / 'other')
    with pytest.raises(BagError, match='not open'):
        writer.add_topic(STEP_TOPIC, FLOAT_ARRAY)
    with writer:
        with pytest.raises(BagError, match='was not added'):
            writer.write(STEP_TOPIC, b'', 1)
        with pytest.raises(BagError, match='no Nothing.msg of package std_msgs'):
            writer.add_topic('/x', 'std_msgs/msg/Nothing')
    with pytest.raises(BagError, match='writer is closed'):
        writer.write(STEP_TOPIC, b'', 1)
    reader = Reader(path)
    with pytest.raises(BagError, match='reader is new'):
        next(reader.messages())


@pytest.mark.parametrize('type_name, kind', [
    ('os/msg/Path', 'type not installed'), ('antigravity/msg/X', 'type not installed'), ('../x', 'type name'),
    ('std_msgs/msg/Nothing', 'type not installed'), ('std_srvs/msg/Trigger', 'type not installed'),
    ('std_msgs/String', 'type name'), ('std_msgs/msg/String/../x', 'type name'), ('Std/msg/X', 'type name'),
])
def test_bag_message_types_imports_only_installed_interface_packages(type_name, kind):
    with pytest.raises(InvalidMessage, match=re.escape(type_name)) as caught:
        message_class(type_name)
    assert caught.value.kind == kind
    assert 'antigravity' not in sys.modules and message_class('std_msgs/msg/String') is String


def test_bag_read_steps_checks_rows_against_every_recorded_env_node(tmp_path):
    """Two env nodes of one problem (env indices [0, 3) and [3, 6)): both kept; a third problem's info is not."""
    second = EnvInfo(env='hallway', num_envs=3, observation_size=1, num_actions=2, first_env_index=3)
    other = EnvInfo(env='gridworld', num_envs=3, observation_size=1, num_actions=4, first_env_index=6)
    batches = step_rows(12)
    shifted = [rows.copy() for rows in batches]
    for rows in shifted:
        rows[:, ENV_INDEX] += 3
    with Writer(tmp_path / 'more') as writer:
        writer.add_topic(ENV_INFO_TOPIC, STRING)
        writer.add_topic(STEP_TOPIC, FLOAT_ARRAY)
        for number, info in enumerate((INFO, second, other)):
            writer.write(ENV_INFO_TOPIC, serialize_message(encode_env_info(info)), 1_000 + number)
        for number, rows in enumerate(part for pair in zip(batches, shifted) for part in pair):
            writer.write(STEP_TOPIC, encode_float64_multiarray(rows, step_columns_label(1, 1)), 10_000 + number)
    with pytest.warns(BagWarning, match=r"skipped 1 message \(env_info of another env\).*'gridworld'"):
        steps = read_steps(tmp_path / 'more')
    np.testing.assert_array_equal(steps.rows, np.vstack([part for pair in zip(batches, shifted) for part in pair]))
    with pytest.raises(BagError, match='gridworld'):
        read_steps(tmp_path / 'more', strict=True)


def test_bag_reads_a_chunk_zstd_squeezed_to_its_limit(tmp_path):
    """A message of one byte repeated (a blank image, an empty grid) compresses 30,000-fold: a real chunk, read."""
    data = encode_float64_multiarray(np.zeros((1 << 19, 1)), 'blank')  # 4 MiB of zeros
    with Writer(tmp_path / 'blank', compression='zstd') as writer:
        writer.add_topic(STEP_TOPIC, FLOAT_ARRAY, [qos_profile(depth=1)])
        writer.write(STEP_TOPIC, data, 1_000)
    with warnings.catch_warnings():
        warnings.simplefilter('error', BagWarning)  # a skipped chunk fails here, naming itself
        with Reader(tmp_path / 'blank') as reader:
            assert [m.data for m in reader.messages()] == [data]
